"""Stereo data: procedural synthetic pairs."""
from .synthetic import SyntheticConfig, synthetic_pair

__all__ = ["SyntheticConfig", "synthetic_pair"]
