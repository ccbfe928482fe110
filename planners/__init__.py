"""Planner plugins, registered through the `fsdbench.planners` entry-point group."""
