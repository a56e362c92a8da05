"""A surface: geometry + feed + element pattern, and what one asks of it (eqs. 1 and 2)."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from rishw.errors import ConfigError
from rishw.model import feed as feeds
from rishw.model import pattern, synthesis
from rishw.model.geometry import Geometry, direction


@dataclass(frozen=True, eq=False)
class Surface:
    geometry: Geometry = field(default_factory=Geometry)
    feed: feeds.Feed | None = None
    element_q: float = 1.0

    def __post_init__(self) -> None:
        if self.feed is None:
            object.__setattr__(self, "feed", feeds.horn(self.geometry))
        if self.feed.amplitude.shape != self.geometry.shape:
            raise ConfigError(f"feed has shape {self.feed.amplitude.shape}, the surface is {self.geometry.shape}")
        if not (isinstance(self.element_q, (int, float)) and 0 <= self.element_q <= 20):
            raise ConfigError(f"element_q={self.element_q!r}: must be from 0 to 20")

    # --- tables ---------------------------------------------------------------------------
    def check_table(self, table, what: str = "code table") -> np.ndarray:
        """The table as a validated uint8 (rows, cols) array, or a ConfigError saying why not."""
        arr = np.asarray(table)
        if arr.shape != self.geometry.shape:
            raise ConfigError(f"{what} has shape {arr.shape}, the surface needs {self.geometry.shape} (rows x cols)")
        if arr.size and (not np.issubdtype(arr.dtype, np.number) or np.any(arr != np.round(arr))
                         or arr.min() < 0 or arr.max() >= self.geometry.levels):
            raise ConfigError(f"{what} holds states outside 0..{self.geometry.levels - 1} "
                              f"({self.geometry.bits} bit(s) per element)")
        return arr.astype(np.uint8)

    def weights(self, tables) -> np.ndarray:
        """Complex weight of each element for one (M, N) or many (K, M, N) tables."""
        return self.feed.weights * np.exp(1j * synthesis.state_phase(tables, self.geometry.bits))

    # --- eq. 2 ----------------------------------------------------------------------------
    def field(self, tables, u) -> np.ndarray:
        """Complex far field of the table(s) toward directions u (P, 3): (P,) or (K, P)."""
        return self.field_of_weights(self.weights(tables), u)

    def field_of_weights(self, weights, u) -> np.ndarray:
        g = self.geometry
        return pattern.array_field(weights, g.row_offsets(), g.col_offsets(), g.k, u, self.element_q)

    def field_pairs(self, weights, u) -> np.ndarray:
        """Field of weight table k toward direction k, for K pairs (K, M, N) and (K, 3): (K,)."""
        g = self.geometry
        u = np.asarray(u, dtype=float).reshape(-1, 3)
        a = np.exp(1j * g.k * (u[:, :2] @ g.col_offsets().T))  # (K, N)
        b = np.exp(1j * g.k * (u[:, :2] @ g.row_offsets().T))  # (K, M)
        return np.einsum("kmn,kn,km->k", weights, a, b) * pattern.element_factor(u, self.element_q)

    def level_db(self, tables, az_deg, el_deg=0.0) -> np.ndarray:
        """Level toward (az, el) relative to the peak of the broadside table, in dB."""
        u = direction(az_deg, el_deg)
        shape = u.shape[:-1]
        power = np.abs(self.field(tables, u.reshape(-1, 3))) ** 2
        power = power.reshape(power.shape[:-1] + shape)
        return 10 * np.log10(np.maximum(power, 1e-300) / self.reference_power)

    # --- eq. 1 ----------------------------------------------------------------------------
    def steering(self, u0) -> np.ndarray:
        """(M, N) contribution of each element toward u0 before its state phase is applied."""
        g = self.geometry
        u0 = np.asarray(u0, dtype=float)
        phase = g.k * (g.positions() @ u0)
        return self.feed.weights * np.exp(1j * phase) * pattern.element_factor(u0, self.element_q)

    def required_phase(self, az_deg: float, el_deg: float = 0.0, phi0: float = 0.0) -> np.ndarray:
        """Eq. 1 before quantisation, in radians."""
        g = self.geometry
        return phi0 + synthesis.geometric_phase(g.k, g.positions(), direction(az_deg, el_deg), self.feed.phase_rad)

    def synthesize(self, az_deg: float, el_deg: float = 0.0, phi0: float | None = None,
                   coherent_with=None, coherent_toward: tuple[float, float] | None = None
                   ) -> tuple[np.ndarray, float]:
        """Code table for (az, el) and the phi0 used.

        phi0=None picks the phi0 that maximises the level toward the target; a number fixes it;
        coherent_with=<previous table> picks the phi0 whose field toward `coherent_toward`
        (default: the target) is most in phase with the previous table's there, so that mixtures
        of the two (row-by-row) add up toward the terminal in the middle of the move.
        """
        g = self.geometry
        u0 = direction(az_deg, el_deg)
        geo = synthesis.geometric_phase(g.k, g.positions(), u0, self.feed.phase_rad)
        if phi0 is None:
            reference = None
            toward = u0
            if coherent_with is not None:
                if coherent_toward is not None:
                    toward = direction(*coherent_toward)
                reference = complex(self.field(self.check_table(coherent_with, "previous table"), toward[None])[0])
            phi0 = synthesis.best_phi0(geo, g.bits, self.steering(toward), reference)
        return synthesis.quantize(phi0 + geo, g.bits), float(phi0)

    # --- references -----------------------------------------------------------------------
    @cached_property
    def broadside_table(self) -> np.ndarray:
        return self.synthesize(0.0, 0.0)[0]

    @cached_property
    def _reference_peak(self) -> tuple[float, float, float]:
        """(power, az, el) of the broadside table's peak, found on a coarse then a fine grid."""
        az0, el0, half, step = 0.0, 0.0, 8.0, 0.25
        for _ in range(3):
            axis = np.arange(-half, half + step / 2, step)
            az, el = np.meshgrid(az0 + axis, el0 + axis, indexing="ij")
            power = np.abs(self.field(self.broadside_table, direction(az, el).reshape(-1, 3))) ** 2
            i = int(np.argmax(power))
            az0, el0 = float(az.ravel()[i]), float(el.ravel()[i])
            half, step = 2 * step, step / 10
        return float(power[i]), az0, el0

    @property
    def reference_power(self) -> float:
        """|E|^2 at the peak of the broadside table: the 0 dB of every level_db."""
        return self._reference_peak[0]

    def directivity_dbi(self, table, az_deg: float = 0.0, el_deg: float = 0.0) -> float:
        """4 pi |E(u)|^2 / integral of |E|^2 over the forward hemisphere, in dBi."""
        table = self.check_table(table)
        total = pattern.directivity_integral(lambda u: self.field(table, u))
        peak = np.abs(self.field(table, direction(az_deg, el_deg)[None])[0]) ** 2
        return float(10 * np.log10(4 * np.pi * peak / total))

    @cached_property
    def reference_directivity_dbi(self) -> float:
        """Directivity of the broadside table at its peak: the gain behind 0 dB."""
        _, az, el = self._reference_peak
        return self.directivity_dbi(self.broadside_table, az, el)
