"""Neural-network building blocks (spectral layers, FiLM, U-Nets) shared by the learned planners."""
