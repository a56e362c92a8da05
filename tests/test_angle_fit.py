"""The angle fit on a synthetic position stream: a 10 ms SYNC, 0.1 mdeg counts, the emulated
drive's 0.2% speed ripple at 3 Hz, stamps that now and then come late (a loaded host)."""

import math

import numpy as np
import pytest

from rishw.drivers.turntable.base import PositionSample
from rishw.session.angle_fit import AngleFit

SPEED = 10.0
PERIOD_S = 0.01


def stream(seconds: float, slower_from_s: float = math.inf, factor: float = 1.0, late_share: float = 0.0,
           seed: int = 0, late_run: tuple[float, float, float, float] | None = None):
    """(true time s, true angle deg, sample) every SYNC period; late_run = (from s, to s, least
    and most lateness s): every stamp in it late (a host that fell behind for a while)."""
    rng = np.random.default_rng(seed)
    t = angle = 0.0
    while t < seconds:
        speed = SPEED * (1 + 0.002 * math.sin(2 * math.pi * 3 * t)) * (factor if t >= slower_from_s else 1.0)
        t, angle = t + PERIOD_S, angle + speed * PERIOD_S
        late_s = rng.uniform(0.0005, 0.003) if rng.random() < late_share else 0.0
        if late_run is not None and late_run[0] <= t < late_run[1]:
            late_s = rng.uniform(late_run[2], late_run[3])
        stamp_ns = int((t + rng.normal(0, 20e-6) + late_s) * 1e9)
        yield t, angle, PositionSample(t_ns=stamp_ns, angle_deg=round(angle * 1e4) / 1e4, velocity_deg_s=speed)


def crossing_errors_mdeg(fit: AngleFit, samples, targets_deg, lead_s: float = 0.04) -> np.ndarray:
    """The true angle at each target's crossing as last predicted at least lead_s before it."""
    truth, predicted = [], {}
    for t, angle, sample in samples:
        fit.add(sample)
        truth.append((t, angle))
        line = fit.line()
        for target in targets_deg if line is not None else ():
            at_s = line.time_at(target) / 1e9
            if at_s - t > lead_s:
                predicted[target] = at_s
    truth = np.array(truth)
    return np.array([abs(np.interp(at_s, truth[:, 0], truth[:, 1]) - target) * 1e3
                     for target, at_s in predicted.items()])


@pytest.mark.parametrize("late", [dict(late_share=0.05), dict(late_run=(1.5, 1.7, 0.0005, 0.003)),
                                  dict(late_run=(1.5, 1.8, 0.002, 0.002)), dict(late_run=(1.5, 1.62, 0.0005, 0.0005))],
                         ids=["scattered", "a run of random lateness", "a run 2 ms late", "a run 0.5 ms late"])
def test_a_steady_table_never_restarts_the_fit_even_with_late_stamps(late):
    """Late stamps are not a change of speed: scattered, they leave the newest positions off
    any one line; a run of them lies beside the old line and never meets it (a first version
    restarted on a run 0.5-1 ms late and then missed by 5-35 mdeg)."""
    for seed in range(5):
        fit = AngleFit(SPEED)
        errors = crossing_errors_mdeg(fit, stream(3.0, seed=seed, **late), np.arange(16, 28, 0.25))
        assert fit.restarts == 0
        # the ripple's 1 mdeg and a count; a run 2 ms late moves the line while it lasts
        assert np.median(errors) < 2.0 and errors.max() < (25.0 if "late_run" in late else 2.0), errors


@pytest.mark.parametrize("factor", [0.99, 1.01])
def test_a_slower_or_faster_table_restarts_the_fit_and_its_crossings_follow(factor):
    """1% slower or faster from 14 deg on (after a second at speed, as a run's pre-roll gives): the
    crossings 0.2 s and more after it are met within 3 mdeg (measured 0.1-2.3; a fit over its
    whole 1 s window: 10-15 mdeg)."""
    for seed in range(5):
        fit = AngleFit(SPEED)
        errors = crossing_errors_mdeg(fit, stream(2.05, slower_from_s=1.4, factor=factor, seed=seed),
                                      np.arange(16.0, 20.0, 0.625))
        assert fit.restarts >= 1
        assert abs(fit._samples[0][0] / 1e9 - 1.4) < 0.03, "restarted where the speed changed"
        assert errors.max() < 3.0, errors
        assert abs(fit.line().velocity_deg_s - factor * SPEED) < 0.002 * SPEED


def test_the_fit_is_computed_once_per_sample():
    fit = AngleFit(SPEED)
    samples = stream(1.0)
    for _ in range(50):
        fit.add(next(samples)[2])
    line = fit.line()
    assert fit.line() is line
    fit.add(next(samples)[2])
    assert fit.line() is not line and fit.line().samples == line.samples + 1
    fit.add(PositionSample(t_ns=line.ref_ns + 20_000_000, angle_deg=5.0, velocity_deg_s=0.0))  # stopped
    assert fit.line() is None
