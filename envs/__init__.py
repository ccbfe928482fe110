"""Environment plugins, registered through the `fsdbench.envs` entry-point group."""
