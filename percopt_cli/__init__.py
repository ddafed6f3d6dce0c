"""percopt: perception-based sampled-data optimization of dynamical systems."""

__version__ = "0.1.0"
