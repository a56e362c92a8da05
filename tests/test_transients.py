"""Switching transients: the dip comes out of the field sum and scales with simultaneous flips."""

import numpy as np
import pytest

from rishw.errors import ConfigError
from rishw.model import Surface, direction
from rishw.model.transients import SurfaceState, TransientModel


@pytest.fixture(scope="module")
def surface():
    return Surface()


def level(surface, weights, az):
    return float(10 * np.log10(np.abs(surface.field_of_weights(weights, direction(az, 0)[None])[0]) ** 2
                               / surface.reference_power))


def dip_profile(surface, before, after, az, seed=0, t_end=8e-3, dt=1e-5):
    state = SurfaceState(surface.feed, 1, before, TransientModel(seed=seed))
    state.switch(0.0, after)
    steady = min(float(surface.level_db(before, az)), float(surface.level_db(after, az)))
    times = np.arange(0, t_end, dt)
    return times, np.array([steady - level(surface, state.weights(t), az) for t in times]), state


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_whole_table_switch_collapses_the_beam(surface, seed):
    before = surface.synthesize(0.0)[0]
    after = surface.synthesize(10.0)[0]
    assert np.count_nonzero(before != after) >= 100
    times, dip, state = dip_profile(surface, before, after, 5.0, seed)
    deep = times[dip >= 15.0]
    assert len(deep) and deep.max() - deep.min() >= 2e-3, "at least 15 dB down for at least 2 ms"
    assert state.settled(20e-3) and not state.settled(1e-3)
    np.testing.assert_allclose(state.weights(20e-3), state.steady_weights(after))


@pytest.mark.parametrize("row", [0, 7, 15])
def test_one_row_switch_moves_level_less_than_1db(surface, row):
    before = surface.synthesize(0.0)[0]
    target = surface.synthesize(10.0, coherent_with=before, coherent_toward=(5.0, 0.0))[0]
    after = before.copy()
    after[row] = target[row]
    after[row, :] ^= 1 if np.count_nonzero(after[row] != before[row]) == 0 else 0
    assert np.count_nonzero(after != before) <= 16
    _, dip, _ = dip_profile(surface, before, after, 2.0, t_end=2e-4, dt=2e-6)
    assert dip.max() < 1.0


def test_full_row_of_16_flips_is_below_every_margin(surface):
    before = surface.synthesize(0.0)[0]
    after = before.copy()
    after[8] ^= 1  # all 16 elements of one row flip
    _, dip, _ = dip_profile(surface, before, after, 0.0, t_end=2e-4, dt=2e-6)
    assert dip.max() < 1.0


def test_disturbance_grows_with_simultaneous_flips(surface):
    """Elements thrown off their state 0.5 ms after a switch (own transitions over): none for a row."""
    before = surface.synthesize(0.0)[0]
    order = np.random.default_rng(5).permutation(before.size)
    disturbed = []
    for n in (8, 16, 32, 64, 128, 256):
        after = before.ravel().copy()
        after[order[:n]] ^= 1
        after = after.reshape(before.shape)
        state = SurfaceState(surface.feed, 1, before, TransientModel())
        state.switch(0.0, after)
        disturbed.append(int(np.count_nonzero(~np.isclose(state.weights(5e-4), state.steady_weights(after)))))
    assert disturbed == sorted(disturbed)
    assert disturbed[:2] == [0, 0] and disturbed[-1] == before.size


def test_transients_are_seeded(surface):
    before = surface.synthesize(0.0)[0]
    after = surface.synthesize(10.0)[0]
    a = SurfaceState(surface.feed, 1, before, TransientModel(seed=7))
    b = SurfaceState(surface.feed, 1, before, TransientModel(seed=7))
    c = SurfaceState(surface.feed, 1, before, TransientModel(seed=8))
    for s in (a, b, c):
        s.switch(1.0, after)
    np.testing.assert_array_equal(a.weights(1.001), b.weights(1.001))
    assert not np.array_equal(a.weights(1.001), c.weights(1.001))


def test_disabled_model_and_switch_order(surface):
    before = surface.synthesize(0.0)[0]
    after = surface.synthesize(10.0)[0]
    state = SurfaceState(surface.feed, 1, before, TransientModel(enabled=False))
    state.switch(1.0, after)
    np.testing.assert_allclose(state.weights(1.0), state.steady_weights(after))
    np.testing.assert_array_equal(state.table_at(0.5), before)
    with pytest.raises(ValueError, match="before the last"):
        state.switch(0.5, before)


@pytest.mark.parametrize("kwargs", [dict(recovery_s=0), dict(margin_min=2, margin_max=1), dict(seed=-1),
                                    dict(unbiased_amplitude=2)])
def test_bad_parameters(kwargs):
    with pytest.raises(ConfigError):
        TransientModel(**kwargs)
