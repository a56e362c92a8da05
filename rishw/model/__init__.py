"""The physics of the surface: geometry, feed, eq. 1 (synthesis), eq. 2 (pattern), link budget.

Pure numpy, no I/O other than reading a measured feed from files.
"""

from rishw.model.feed import Feed, from_files, horn, uniform
from rishw.model.geometry import Geometry, direction
from rishw.model.link import Link
from rishw.model.surface import Surface

__all__ = ["Feed", "Geometry", "Link", "Surface", "direction", "from_files", "horn", "uniform"]
