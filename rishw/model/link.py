"""Link budget: from a level relative to the broadside peak to an absolute received power.

A reflectarray re-radiates what its feed delivers, whatever the code table, so its gain toward
any direction is the broadside peak directivity shifted by the level there:

    P_rx [dBm] = P_tx + D_ref + level_db + G_terminal - FSPL(d) - losses
    FSPL(d)    = 20 log10(4 pi d / lambda)

P_tx is the power into the feed horn, D_ref the directivity of the broadside table at its peak
(computed from the pattern), losses lump spillover, element insertion loss and the radome
(the paper measured about 4 dB below its simulation and names 1 dB + 1 dB of them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rishw.errors import ConfigError


@dataclass(frozen=True)
class Link:
    tx_power_dbm: float = 10.0
    terminal_gain_dbi: float = 10.0
    distance_m: float = 20.0
    losses_db: float = 2.0

    def __post_init__(self) -> None:
        if not (isinstance(self.distance_m, (int, float)) and 0.01 <= self.distance_m <= 1e6):
            raise ConfigError(f"distance_m={self.distance_m!r}: must be from 0.01 to 1e6 metres")
        for name in ("tx_power_dbm", "terminal_gain_dbi", "losses_db"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and -200 <= value <= 200):
                raise ConfigError(f"{name}={value!r}: must be a number of dB from -200 to 200")

    def free_space_loss_db(self, wavelength_m: float) -> float:
        return float(20 * np.log10(4 * np.pi * self.distance_m / wavelength_m))

    def offset_db(self, surface) -> float:
        """What to add to level_db to get dBm at the terminal."""
        return (self.tx_power_dbm + surface.reference_directivity_dbi + self.terminal_gain_dbi
                - self.free_space_loss_db(surface.geometry.wavelength_m) - self.losses_db)
