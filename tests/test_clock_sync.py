"""The device clock fit: a line under every (earliest host bound, device reading) point."""

import numpy as np
import pytest

from rishw.drivers.clock_sync import ClockHistory, fit, lower_envelope

OFFSET_US, DRIFT_PPM, FLOOR_US = 123_456.0, 50.0, 10.0


def samples(seconds: float, per_s: float = 20.0, seed: int = 1) -> list[tuple[int, int, int]]:
    """Round trips whose one-way delay is a floor plus a heavy tail, as over a pty on a busy host."""
    rng = np.random.default_rng(seed)
    host = np.sort(rng.uniform(0, seconds * 1e9, int(seconds * per_s))).astype(np.int64) + 5_000_000_000
    delay_us = FLOOR_US + rng.exponential(60.0, host.size) + (rng.random(host.size) < 0.1) * rng.exponential(2000.0, host.size)
    true_host_ns = host + delay_us * 1000
    device = np.floor(OFFSET_US + (true_host_ns - 5_000_000_000) * (1 + DRIFT_PPM * 1e-6) / 1000).astype(np.int64)
    latest = true_host_ns + 100_000 + rng.exponential(60_000.0, host.size)  # processing, then the way back
    return [(int(h), int(t), int(d)) for h, t, d in zip(host, latest, device)]


def true_device_us(host_ns: int) -> float:
    return OFFSET_US + (host_ns - 5_000_000_000) * (1 + DRIFT_PPM * 1e-6) / 1000


def test_finds_the_delay_floor_through_a_heavy_tail():
    pts = samples(30)
    f = fit(pts)
    assert f.samples == len(pts)
    assert abs(f.drift_ppm - DRIFT_PPM) < 0.5
    ahead = pts[-1][0] + 200_000_000
    error = f.device_us(ahead) - true_device_us(ahead)  # the fit is late by the floor it cannot observe
    assert FLOOR_US - 2 < error < FLOOR_US + 3
    assert f.host_ns(f.device_us(ahead)) == pytest.approx(ahead, abs=2)


def test_the_line_runs_under_every_point_and_touches_the_hull():
    pts = samples(10, seed=7)
    x = np.array([(p[0] - pts[0][0]) / 1e3 for p in pts])
    y = np.array([p[2] for p in pts], dtype=float)
    slope, intercept = lower_envelope(x, y)
    gap = y - (intercept + slope * x)
    assert gap.min() > -1e-6 and np.sum(np.abs(gap) < 1e-6) >= 2


def test_equal_host_instants_keep_the_lowest_point_under_the_line():
    rng = np.random.default_rng(5)
    for _ in range(200):
        x = rng.integers(0, 6, 12).astype(float)
        if np.ptp(x) == 0:
            continue
        y = rng.integers(0, 50, 12).astype(float)
        slope, intercept = lower_envelope(x, y)
        assert np.min(y - (intercept + slope * x)) > -1e-9


def test_a_short_history_fits_the_offset_only():
    pts = samples(1.0)
    f = fit(pts)
    assert f.rate == 1.0
    error = f.device_us(pts[0][0]) - true_device_us(pts[0][0])
    assert FLOOR_US - 2 < error < FLOOR_US + 60, "at most the drift over the 1 s of history above the floor"


def test_one_sample_is_not_a_fit():
    with pytest.raises(ValueError, match="at least two"):
        fit(samples(1.0)[:1])


def test_history_keeps_its_window():
    history = ClockHistory(window_s=10)
    for p in samples(30):
        assert history.add(p) == "added"
    history.fit(now_ns=history.samples[-1][0] + 5e9)
    span_s = (history.samples[-1][0] - history.samples[0][0]) / 1e9
    assert 4.5 < span_s <= 5


def test_one_wrong_reading_is_held_back_and_dropped():
    pts = samples(30)
    history = ClockHistory()
    for p in pts[:-100]:
        history.add(p)
    h, late, d = pts[-100]
    assert history.add((h, late, d - 3000)) == "held", "3 ms low: a stale or garbled reading"
    for p in pts[-99:]:
        assert history.add(p) == "added"
    assert history.fit(pts[-1][0]) == fit(pts[:-100] + pts[-99:])


def test_two_wrong_readings_that_disagree_are_both_dropped():
    pts = samples(10)
    history = ClockHistory()
    for p in pts[:100]:
        history.add(p)
    (h1, l1, d1), (h2, l2, d2) = pts[100:102]
    assert history.add((h1, l1, d1 - 3000)) == "held"
    assert history.add((h2, l2, d2 + 9000)) == "held"
    assert history.add(pts[102]) == "added" and history.held is None
    assert list(history.samples) == pts[:100] + [pts[102]]


def test_a_restarted_clock_starts_a_new_history():
    pts = samples(10)
    history = ClockHistory()
    for p in pts[:100]:
        history.add(p)
    restart_us = pts[100][2]
    after = [(h, late, d - restart_us) for h, late, d in pts[100:]]  # counts from 0 again
    assert history.add(after[0]) == "held"
    assert history.add(after[1]) == "restarted"
    assert list(history.samples) == after[:2] and history.restarts == 1
