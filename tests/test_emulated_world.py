"""The emulated chamber's truth stays exact and small: a reading measures a switching transient
wherever it falls in its aperture, and the World's memory is bounded however long it runs."""

from __future__ import annotations

import numpy as np
import pytest

from rishw.emulators import world as world_mod
from rishw.emulators.powermeter import PowerMeter
from rishw.emulators.world import World

T0_NS = 10_000_000_000


def _reference_dbm(world: World, start_ns: int, count: int, period_s: float) -> np.ndarray:
    """The mean power over each aperture on a 0.5 us grid: the brute-force truth."""
    out = []
    for i in range(count):
        times = start_ns + int(i * period_s * 1e9) + np.arange(0, int(period_s * 1e9), 500)
        out.append(10 * np.log10(np.mean(10 ** (world.levels_db(times) / 10))))
    return np.array(out) + world.link.offset_db(world.surface)


def _world_with(switches: list[tuple[int, str]], **world_args) -> World:
    world = World(**world_args)
    start, target = world.surface.synthesize(0.0)[0], world.surface.synthesize(5.0)[0]
    world.apply(start, T0_NS - 1_000_000_000)
    for at_ns, kind in switches:
        table = target if kind == "whole" else world.table().copy()
        if kind == "row":
            table[3] = 1 - table[3]
        world.apply(table, at_ns)
    return world


@pytest.mark.parametrize("offset_us", [0.0, 3.0, 123.4, 251.0, 480.0, 499.0])
@pytest.mark.parametrize("aperture_s", [0.5e-3, 12.5e-3])
@pytest.mark.parametrize("transients", [True, False], ids=["transients", "no-transients"])
def test_a_reading_measures_a_switch_wherever_it_falls(offset_us, aperture_s, transients):
    """Also without transients ([transient] enabled = false), where a switch is only a step in
    level: it fell between the coarse points and was read 1.4-2.9 dB off."""
    from rishw.model.transients import TransientModel

    extra = {} if transients else {"transient": TransientModel(enabled=False)}
    world = _world_with([(T0_NS + int(offset_us * 1e3), "whole"), (T0_NS + 30_000_000 + int(offset_us * 1e3), "row")],
                        **extra)
    meter = PowerMeter(world, noise_db=0.0, floor_dbm=-200.0)
    start, count = T0_NS - 2_000_000, int(np.ceil(0.06 / aperture_s))
    got = meter.readings_dbm(start, count, aperture_s)
    np.testing.assert_allclose(got, _reference_dbm(world, start, count, aperture_s), atol=0.05)


def test_a_single_rows_50_us_transition_shows_in_its_reading():
    world = _world_with([(T0_NS + 200_000, "row")])
    meter = PowerMeter(world, noise_db=0.0, floor_dbm=-200.0)
    got = meter.readings_dbm(T0_NS, 1, 0.5e-3)
    truth = _reference_dbm(world, T0_NS, 1, 0.5e-3)
    assert abs(got[0] - truth[0]) < 0.01


def test_the_world_stays_bounded_at_the_links_frame_rate(monkeypatch):
    monkeypatch.setattr(world_mod, "MAX_SWITCHES", 5_000)
    monkeypatch.setattr(world_mod, "LATCH_LOG", 3_000)
    world = World()
    rows = [world.surface.synthesize(a)[0] for a in (0.0, 5.0)]
    n, spacing_ns = 40_000, 40_000  # a latch every 40 us: more than a 3 Mbaud link carries
    for k in range(n):
        world.apply(rows[k % 2], T0_NS + k * spacing_ns, "latch", seq=k)
    assert len(world._state) <= 5_000 + 1024, "what a measurement can still ask for, and no more"
    assert len(world.latches) == 3_000
    latches, count = world.latches_since(n - 10)
    assert count == n and [e["seq"] for e in latches] == list(range(n - 10, n))
    assert world.latches_since(0)[0][0]["seq"] == n - 3_000, "the log's oldest kept entry"
    # the recent past is still exact
    meter = PowerMeter(world, noise_db=0.0, floor_dbm=-200.0)
    end_ns = T0_NS + n * spacing_ns
    np.testing.assert_allclose(meter.readings_dbm(end_ns - 2_000_000, 4, 0.5e-3),
                               _reference_dbm(world, end_ns - 2_000_000, 4, 0.5e-3), atol=0.05)
