"""Eq. 1: the code table that points the beam at a direction, quantised to 2**bits states.

phi_req_mn = phi0 - k u0 . r_mn - phi_mn_init, then each element takes the nearest of the
states whose phases are 2 pi s / 2**bits. The reference phase phi0 is free: it shifts every
required phase at once, and which elements round up or down depends on it. Only the finitely
many breakpoints where some element changes its state matter, so the best phi0 is found
exactly by trying one value between each pair of neighbouring breakpoints.
"""

from __future__ import annotations

import numpy as np


def step_rad(bits: int) -> float:
    """Phase between neighbouring states."""
    return 2 * np.pi / (1 << bits)


def state_phase(table: np.ndarray, bits: int) -> np.ndarray:
    """Phase in radians of each state: 2 pi s / 2**bits (1 bit: state b has phase pi b)."""
    return np.asarray(table, dtype=float) * step_rad(bits)


def quantize(phase_rad: np.ndarray, bits: int) -> np.ndarray:
    """Nearest state to each phase, as a uint8 code table."""
    levels = 1 << bits
    return (np.rint(np.asarray(phase_rad) / step_rad(bits)).astype(np.int64) % levels).astype(np.uint8)


def geometric_phase(k: float, positions: np.ndarray, u0: np.ndarray, phase_init: np.ndarray) -> np.ndarray:
    """Eq. 1 without phi0: -k u0 . r_mn - phi_mn_init."""
    return -k * (positions @ np.asarray(u0, dtype=float)) - phase_init


def phi0_candidates(geo_phase: np.ndarray, bits: int) -> np.ndarray:
    """One phi0 in [0, step) for each distinct quantised table: midpoints between breakpoints."""
    step = step_rad(bits)
    breaks = np.unique(np.mod(0.5 * step - geo_phase.ravel(), step))
    upper = np.append(breaks[1:], breaks[0] + step)
    return np.mod((breaks + upper) / 2, step)


def best_phi0(geo_phase: np.ndarray, bits: int, steering: np.ndarray,
              reference: complex | None = None) -> float:
    """phi0 that maximises the level toward u0 or, given the previous table's field `reference`
    toward the same direction, the part of the new field that is in phase with it.

    steering: (M, N) complex A exp(j phi_init) exp(j k u0.r) cos^qe, so E = sum steering * exp(j phi).
    """
    step = step_rad(bits)
    candidates = phi0_candidates(geo_phase, bits)
    if reference is not None:  # states shifted by whole steps give the same |E| but another phase
        candidates = (candidates[:, None] + step * np.arange(1 << bits)[None, :]).ravel()
    states = quantize(candidates[:, None] + geo_phase.ravel()[None, :], bits)
    fields = np.exp(1j * states * step) @ steering.ravel()
    if reference is None:
        score = np.abs(fields)
    else:
        score = np.real(fields * np.conj(reference)) / max(abs(reference), 1e-300)
    return float(np.mod(candidates[int(np.argmax(score))], 2 * np.pi))
