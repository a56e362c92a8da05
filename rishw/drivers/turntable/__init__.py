"""Turntable drivers: one interface (base.Turntable), a CiA 402 drive and an ASCII positioner."""

from rishw.drivers.turntable.base import (PositionSample, Turntable, TurntableError, TurntableFault,
                                          TurntableLimitError, TurntableStatus)

__all__ = ["PositionSample", "Turntable", "TurntableError", "TurntableFault", "TurntableLimitError",
           "TurntableStatus"]
