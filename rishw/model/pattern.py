"""Eq. 2: the far field of a code table, vectorised over many tables and many directions.

E(u) = cos^qe(theta) * sum_mn A_mn exp(j phi_init) exp(j phi_mn) exp(j k u . r_mn)

Because the elements sit on a grid, r_mn = R_m + C_n and the steering phase factorises:
exp(j k u.r_mn) = b_m(u) a_n(u). So the sum over n is one matrix product and the sum over m a
second, batched one: no (directions x elements) exponential is ever formed. Directions are
processed in chunks so that memory stays bounded whatever the number of tables.
"""

from __future__ import annotations

import numpy as np

# Upper bound on complex numbers held in one intermediate (directions x tables x rows): 64 MB.
_CHUNK_ELEMENTS = 4_000_000


def element_factor(u: np.ndarray, qe: float) -> np.ndarray:
    """cos^qe(theta) of each direction, zero behind the surface."""
    uz = u[..., 2]
    return np.where(uz > 0, np.abs(uz) ** qe, 0.0)


def array_field(weights: np.ndarray, row_off: np.ndarray, col_off: np.ndarray, k: float,
                u: np.ndarray, qe: float) -> np.ndarray:
    """Field of K weight tables (K, M, N) toward P directions u (P, 3): complex (K, P)."""
    weights = np.asarray(weights, dtype=complex)
    single = weights.ndim == 2
    if single:
        weights = weights[None]
    n_tab, m, n = weights.shape
    u = np.asarray(u, dtype=float).reshape(-1, 3)
    p = u.shape[0]
    col_t = weights.reshape(n_tab * m, n).T  # (N, K*M)
    out = np.empty((n_tab, p), dtype=complex)
    step = max(1, _CHUNK_ELEMENTS // max(1, n_tab * m))
    for start in range(0, p, step):
        uc = u[start:start + step, :2]
        a = np.exp(1j * k * (uc @ col_off.T))  # (Pc, N)
        b = np.exp(1j * k * (uc @ row_off.T))  # (Pc, M)
        partial = (a @ col_t).reshape(-1, n_tab, m)  # (Pc, K, M)
        out[:, start:start + step] = np.matmul(partial, b[:, :, None])[:, :, 0].T
    out *= element_factor(u, qe)[None, :]
    return out[0] if single else out


def directivity_integral(field_fn, n_theta: int = 180, n_phi: int = 720) -> float:
    """Integral of |E|^2 over the forward hemisphere (midpoint rule in theta and phi)."""
    theta = (np.arange(n_theta) + 0.5) * (np.pi / 2 / n_theta)
    phi = (np.arange(n_phi) + 0.5) * (2 * np.pi / n_phi)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    u = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1).reshape(-1, 3)
    power = np.abs(field_fn(u)) ** 2
    d_omega = (np.sin(th) * (np.pi / 2 / n_theta) * (2 * np.pi / n_phi)).reshape(-1)
    return float(np.sum(power * d_omega))


def half_power_width(angle_deg: np.ndarray, level_db: np.ndarray) -> float:
    """Width of the main lobe 3 dB below its peak, interpolated linearly between samples."""
    angle_deg = np.asarray(angle_deg, dtype=float)
    level_db = np.asarray(level_db, dtype=float)
    i = int(np.argmax(level_db))
    target = level_db[i] - 3.0
    edges = []
    for direction_ in (-1, 1):
        j = i
        while 0 <= j + direction_ < len(level_db) and level_db[j + direction_] > target:
            j += direction_
        k = j + direction_
        if not 0 <= k < len(level_db):
            return float("nan")
        frac = (level_db[j] - target) / (level_db[j] - level_db[k])
        edges.append(angle_deg[j] + frac * (angle_deg[k] - angle_deg[j]))
    return float(edges[1] - edges[0])
