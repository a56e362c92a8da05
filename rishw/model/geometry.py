"""Surface geometry: where each element of the code table sits in space.

Conventions (docs/architecture.md): the RIS lies in the x-y plane with boresight +z.
Element (m, n): m is the row (firmware row register, 0 at the top), n the column.
With ``mounting="horizontal"`` a code-table row runs along x, parallel to the scan plane
(x-z, the turntable turns about y); with ``"vertical"`` a row runs along y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rishw.errors import ConfigError

SPEED_OF_LIGHT = 299_792_458.0
MOUNTINGS = ("horizontal", "vertical")


@dataclass(frozen=True)
class Geometry:
    rows: int = 16
    cols: int = 16
    freq_hz: float = 5.8e9
    spacing_wl: float = 0.5
    bits: int = 1
    mounting: str = "horizontal"

    def __post_init__(self) -> None:
        for name in ("rows", "cols"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or not 1 <= value <= 1024:
                raise ConfigError(f"{name}={value!r}: must be a whole number from 1 to 1024")
        if not (isinstance(self.freq_hz, (int, float)) and 1e6 <= self.freq_hz <= 1e12):
            raise ConfigError(f"freq_hz={self.freq_hz!r}: must be a frequency in Hz from 1e6 to 1e12")
        if not (isinstance(self.spacing_wl, (int, float)) and 0.05 <= self.spacing_wl <= 5):
            raise ConfigError(f"spacing_wl={self.spacing_wl!r}: must be in wavelengths, from 0.05 to 5")
        if self.bits not in (1, 2, 3):
            raise ConfigError(f"bits={self.bits!r}: must be 1, 2 or 3 bits per element")
        if self.mounting not in MOUNTINGS:
            raise ConfigError(f"mounting={self.mounting!r}: must be one of {', '.join(MOUNTINGS)}")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def levels(self) -> int:
        """Number of states per element (2**bits)."""
        return 1 << self.bits

    @property
    def wavelength_m(self) -> float:
        return SPEED_OF_LIGHT / self.freq_hz

    @property
    def k(self) -> float:
        """Free-space wavenumber in rad/m."""
        return 2 * np.pi / self.wavelength_m

    @property
    def spacing_m(self) -> float:
        return self.spacing_wl * self.wavelength_m

    def row_offsets(self) -> np.ndarray:
        """(rows, 2) x-y offset of each row; element (m, n) sits at row_offsets[m] + col_offsets[n]."""
        d = self.spacing_m
        centred = (np.arange(self.rows) - (self.rows - 1) / 2) * d
        out = np.zeros((self.rows, 2))
        if self.mounting == "horizontal":
            out[:, 1] = -centred  # row 0 at the top (+y)
        else:
            out[:, 0] = centred
        return out

    def col_offsets(self) -> np.ndarray:
        """(cols, 2) x-y offset of each column."""
        d = self.spacing_m
        centred = (np.arange(self.cols) - (self.cols - 1) / 2) * d
        out = np.zeros((self.cols, 2))
        if self.mounting == "horizontal":
            out[:, 0] = centred
        else:
            out[:, 1] = -centred
        return out

    def positions(self) -> np.ndarray:
        """(rows, cols, 3) element positions in metres (z = 0)."""
        xy = self.row_offsets()[:, None, :] + self.col_offsets()[None, :, :]
        return np.concatenate([xy, np.zeros((self.rows, self.cols, 1))], axis=-1)

    def aperture_m(self) -> float:
        """The larger side of the surface, the D of F/D."""
        return max(self.rows, self.cols) * self.spacing_m


def direction(az_deg, el_deg) -> np.ndarray:
    """Unit vector(s) u = (cos el sin az, sin el, cos el cos az); shape (..., 3)."""
    az = np.radians(np.asarray(az_deg, dtype=float))
    el = np.radians(np.asarray(el_deg, dtype=float))
    az, el = np.broadcast_arrays(az, el)
    return np.stack([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)], axis=-1)
