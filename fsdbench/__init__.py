"""fsdbench: a benchmark reproducing Function-Space Diffusion for Motion Planning (FSD-MP)."""

__version__ = "0.1.0"
