"""Geometry core: primitives and signed distances, robots, the validity checker and its FCL mirror."""
