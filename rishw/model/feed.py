"""Intrinsic element response: amplitude A_mn and initial phase phi_mn_init (the paper's Fig. 2).

A reflectarray's elements are lit by its feed, so each element starts with the amplitude and
phase the feed gives it. Three sources: a modelled horn, plane-wave (uniform) illumination,
or two measured matrices from files.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rishw.errors import ConfigError
from rishw.model.geometry import Geometry

FEED_KINDS = ("horn", "uniform", "file")
HORN_F_OVER_D = 0.8
HORN_Q = 6.0


@dataclass(frozen=True, eq=False)
class Feed:
    """Amplitude (peak 1) and initial phase in radians, both of shape (rows, cols)."""

    amplitude: np.ndarray
    phase_rad: np.ndarray
    kind: str = "custom"

    @property
    def weights(self) -> np.ndarray:
        """A_mn * exp(j phi_mn_init): the complex illumination of each element."""
        return self.amplitude * np.exp(1j * self.phase_rad)


def horn(geometry: Geometry, f_over_d: float = HORN_F_OVER_D, q: float = HORN_Q) -> Feed:
    """A centred feed horn at focal distance F = f_over_d * D on the boresight axis.

    amplitude ~ cos^q(theta_f) * cos(theta_f) / R: the horn's cos^q pattern, the obliquity of
    incidence on the element and spherical spreading; phase = -k R, the path from the phase centre.
    Defaults F/D = 0.8 and q = 6 give an edge taper of about -10 dB, a usual reflectarray design.
    """
    if not 0.1 <= f_over_d <= 10:
        raise ConfigError(f"f_over_d={f_over_d!r}: must be from 0.1 to 10")
    if not 0 <= q <= 50:
        raise ConfigError(f"q={q!r}: must be from 0 to 50")
    focal = f_over_d * geometry.aperture_m()
    pos = geometry.positions()
    radius = np.sqrt(pos[..., 0] ** 2 + pos[..., 1] ** 2 + focal**2)
    cos_f = focal / radius
    amplitude = cos_f**q * cos_f / radius
    amplitude = amplitude / amplitude.max()
    phase = np.mod(-geometry.k * radius, 2 * np.pi)
    return Feed(amplitude, phase, "horn")


def uniform(geometry: Geometry) -> Feed:
    """Plane-wave illumination: A = 1, phi_init = 0 everywhere."""
    return Feed(np.ones(geometry.shape), np.zeros(geometry.shape), "uniform")


def _load_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # numpy warns of an empty file: a reason, not a second line
            if path.suffix == ".npy":
                data = np.load(path, allow_pickle=False)
            else:
                data = np.loadtxt(path, delimiter=",", ndmin=2)
        if np.iscomplexobj(data):
            raise ValueError("complex values; give the amplitude and the phase as two real matrices")
        data = np.asarray(data, dtype=float)
    except (OSError, ValueError, TypeError, UserWarning) as exc:
        raise ConfigError(f"feed {what} file {path}: cannot be read ({exc}); give a .npy or a comma-separated .csv") from None
    if data.shape != shape:
        raise ConfigError(f"feed {what} file {path}: has shape {data.shape}, the surface needs {shape} (rows x cols)")
    if not np.all(np.isfinite(data)):
        raise ConfigError(f"feed {what} file {path}: holds non-finite values (NaN or inf); every entry must be a number")
    return data


def from_files(geometry: Geometry, amplitude_path: str | Path, phase_path: str | Path) -> Feed:
    """A measured surface: linear amplitudes (scaled to peak 1) and phases in radians."""
    amplitude = _load_matrix(Path(amplitude_path), geometry.shape, "amplitude")
    phase = _load_matrix(Path(phase_path), geometry.shape, "phase")
    if np.any(amplitude < 0) or amplitude.max() <= 0:
        raise ConfigError(f"feed amplitude file {amplitude_path}: amplitudes must be >= 0 and not all zero (linear, not dB)")
    return Feed(amplitude / amplitude.max(), np.mod(phase, 2 * np.pi), "file")
