"""rishw: RIS beam-tracking measurement controller and emulated chamber."""

from rishw.errors import RishwError

__all__ = ["RishwError"]
__version__ = "0.1.0"
