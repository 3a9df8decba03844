"""groundmap: multi-sensor ground maps beyond the visible spectrum for ground vehicles.

Implements and extends Milella, Reina and Nielsen, "A multi-sensor robotic platform for ground mapping and
estimation beyond the visible spectrum", Precision Agriculture 20 (2019).
"""

from groundmap._version import __version__
from groundmap.errors import GroundmapError

__all__ = ["GroundmapError", "__version__"]
