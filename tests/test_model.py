"""Physics of the surface model: eqs. 1 and 2 against hand computation and known results."""

import numpy as np
import pytest

from rishw.errors import ConfigError, RishwError
from rishw.model import Geometry, Link, Surface, direction, from_files, horn, uniform
from rishw.model.pattern import half_power_width

AZ = np.round(np.arange(-90, 90.0001, 0.05), 10)


def loop_field(surface: Surface, table: np.ndarray, u: np.ndarray) -> complex:
    """Eq. 2 written out element by element, the reference for the vectorised code."""
    g = surface.geometry
    pos = g.positions()
    total = 0j
    for m in range(g.rows):
        for n in range(g.cols):
            phase = surface.feed.phase_rad[m, n] + 2 * np.pi * table[m, n] / g.levels + g.k * pos[m, n] @ u
            total += surface.feed.amplitude[m, n] * np.exp(1j * phase)
    return total * max(u[2], 0.0) ** surface.element_q


def test_geometry_conventions():
    g = Geometry()
    pos = g.positions()
    assert pos.shape == (16, 16, 3)
    assert g.spacing_m == pytest.approx(299_792_458 / 5.8e9 / 2)
    assert pos[0, 0, 1] > pos[15, 0, 1], "row 0 is at the top (+y)"
    assert pos[0, 15, 0] > pos[0, 0, 0], "columns run along +x for horizontal mounting"
    v = Geometry(mounting="vertical").positions()
    assert v[15, 0, 0] > v[0, 0, 0] and v[0, 0, 1] > v[0, 15, 1], "vertical: rows run along y"
    np.testing.assert_allclose(direction(90, 0), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(direction(0, 90), [0, 1, 0], atol=1e-12)


@pytest.mark.parametrize("kwargs", [dict(rows=0), dict(cols=2000), dict(bits=4), dict(freq_hz=-1),
                                    dict(spacing_wl=0), dict(mounting="diagonal"), dict(rows=1.5)])
def test_geometry_rejects_bad_values(kwargs):
    with pytest.raises(ConfigError) as err:
        Geometry(**kwargs)
    assert next(iter(kwargs)) in str(err.value) and "must" in str(err.value)
    assert isinstance(err.value, RishwError)


@pytest.mark.parametrize("mounting", ["horizontal", "vertical"])
@pytest.mark.parametrize("bits", [1, 2, 3])
def test_vectorised_field_matches_element_loop(mounting, bits):
    s = Surface(Geometry(rows=5, cols=7, bits=bits, mounting=mounting))
    rng = np.random.default_rng(1)
    tables = rng.integers(0, 1 << bits, size=(3, 5, 7))
    u = direction(rng.uniform(-80, 80, 11), rng.uniform(-60, 60, 11))
    field = s.field(tables, u)
    for k in range(3):
        for p in range(11):
            assert field[k, p] == pytest.approx(loop_field(s, tables[k], u[p]), rel=1e-9, abs=1e-12)


def test_field_broadcasting_shapes(horn_surface):
    table = horn_surface.broadside_table
    assert horn_surface.level_db(table, 0.0).shape == ()
    assert horn_surface.level_db(table, AZ[:10]).shape == (10,)
    az, el = np.meshgrid(np.arange(-5, 6), np.arange(-3, 4), indexing="ij")
    assert horn_surface.level_db(table, az, el).shape == (11, 7)
    assert horn_surface.level_db(np.stack([table] * 4), AZ[:10]).shape == (4, 10)


def test_broadside_table_peaks_at_zero(horn_surface):
    level = horn_surface.level_db(horn_surface.broadside_table, AZ)
    assert AZ[np.argmax(level)] == pytest.approx(0.0, abs=0.05)
    assert level.max() == pytest.approx(0.0, abs=1e-6), "0 dB is the broadside peak"


@pytest.mark.parametrize("target", [5.0, 10.0, 20.0, -15.0])
def test_steered_table_peaks_at_target(horn_surface, target):
    table, _ = horn_surface.synthesize(target)
    level = horn_surface.level_db(table, AZ)
    assert abs(AZ[np.argmax(level)] - target) <= 0.5


def test_elevation_steering(horn_surface):
    table, _ = horn_surface.synthesize(0.0, 10.0)
    el = np.arange(-30, 30.01, 0.05)
    level = horn_surface.level_db(table, 0.0, el)
    assert abs(el[np.argmax(level)] - 10.0) <= 0.5


def test_half_power_beamwidth(horn_surface, uniform_surface):
    uniform_bw = half_power_width(AZ, uniform_surface.level_db(uniform_surface.broadside_table, AZ))
    horn_bw = half_power_width(AZ, horn_surface.level_db(horn_surface.broadside_table, AZ))
    assert uniform_bw == pytest.approx(np.degrees(0.886 / 8), abs=0.1), "uniform 8-wavelength aperture"
    assert 6.2 <= uniform_bw < horn_bw <= 8.0, "taper widens the beam"


@pytest.mark.parametrize("target", [10.0, 20.0, 30.0])
def test_one_bit_quantisation_loss(horn_surface, target):
    s = horn_surface
    u = direction(target, 0)[None]
    continuous = s.field_of_weights(s.feed.weights * np.exp(1j * s.required_phase(target)), u)
    table, _ = s.synthesize(target)
    loss = 20 * np.log10(np.abs(continuous) / np.abs(s.field(table, u)))[0]
    assert 3.0 <= loss <= 4.0


def test_more_bits_lose_less():
    losses = []
    for bits in (1, 2, 3):
        s = Surface(Geometry(bits=bits))
        u = direction(20, 0)[None]
        continuous = s.field_of_weights(s.feed.weights * np.exp(1j * s.required_phase(20)), u)
        losses.append(float(20 * np.log10(np.abs(continuous) / np.abs(s.field(s.synthesize(20)[0], u)))[0]))
    assert losses[0] > losses[1] > losses[2] >= 0
    assert losses[1] == pytest.approx(0.9, abs=0.4) and losses[2] < 0.4


def test_mirror_lobe_uniform_versus_horn(horn_surface, uniform_surface):
    target = 20.0
    at = lambda s, t: s.level_db(t, np.array([target, -target]))  # noqa: E731
    main_u, mirror_u = at(uniform_surface, uniform_surface.synthesize(target)[0])
    main_h, mirror_h = at(horn_surface, horn_surface.synthesize(target)[0])
    assert abs(main_u - mirror_u) < 0.5, "1-bit with plane-wave feed: mirror lobe as strong as the main one"
    assert main_h - mirror_h > 10.0, "horn feed suppresses the mirror lobe"


def test_optimal_phi0_beats_every_fixed_phi0(horn_surface):
    s = horn_surface
    table, phi0 = s.synthesize(10.0)
    best = float(s.level_db(table, 10.0))
    trials = [float(s.level_db(s.synthesize(10.0, phi0=p)[0], 10.0)) for p in np.linspace(0, 2 * np.pi, 400)]
    assert best >= max(trials) - 1e-9
    np.testing.assert_array_equal(s.synthesize(10.0, phi0=phi0)[0], table)


def test_coherent_phi0_keeps_mixtures_in_phase(horn_surface):
    """Half the rows from the old table, half from the new: coherent phi0 adds the halves in phase."""
    s = horn_surface
    old = s.broadside_table
    new_coherent, _ = s.synthesize(10.0, coherent_with=old, coherent_toward=(5.0, 0.0))
    fields = []
    for phi0 in np.linspace(0, 2 * np.pi, 64, endpoint=False):
        new = s.synthesize(10.0, phi0=phi0)[0]
        mix = old.copy()
        mix[8:] = new[8:]
        fields.append(float(s.level_db(mix, 5.0)))
    mix = old.copy()
    mix[8:] = new_coherent[8:]
    coherent = float(s.level_db(mix, 5.0))
    assert coherent >= max(fields) - 0.5
    assert coherent - min(fields) > 10.0, "a careless phi0 can cost tens of dB mid-switch"
    assert float(s.level_db(new_coherent, 10.0)) > float(s.level_db(s.synthesize(10.0)[0], 10.0)) - 1.5


def test_directivity_of_uniform_aperture(uniform_surface):
    expected = 10 * np.log10(4 * np.pi * (8.0) ** 2)  # 4 pi A / lambda^2 for an 8 x 8 wavelength aperture
    assert uniform_surface.reference_directivity_dbi == pytest.approx(expected, abs=0.5)


def test_link_budget(horn_surface):
    link = Link()
    fspl = link.free_space_loss_db(horn_surface.geometry.wavelength_m)
    assert fspl == pytest.approx(20 * np.log10(4 * np.pi * 20 * 5.8e9 / 299_792_458), abs=1e-9)
    offset = link.offset_db(horn_surface)
    assert offset == pytest.approx(10 + horn_surface.reference_directivity_dbi + 10 - fspl - 2)
    assert Link(distance_m=40).offset_db(horn_surface) == pytest.approx(offset - 20 * np.log10(2))
    with pytest.raises(ConfigError, match="distance_m"):
        Link(distance_m=0)


def test_vertical_mounting_transposes_the_table():
    h = Surface(Geometry(mounting="horizontal"), uniform(Geometry()))
    v = Surface(Geometry(mounting="vertical"), uniform(Geometry()))
    th, phi_h = h.synthesize(12.0)
    tv, _ = v.synthesize(12.0, phi0=phi_h)
    np.testing.assert_array_equal(tv, th.T)


def test_horn_feed_is_tapered_and_focused():
    f = horn(Geometry())
    assert f.amplitude.max() == pytest.approx(1.0)
    edge_db = 20 * np.log10(f.amplitude[7, 0])
    assert -14 < edge_db < -7, "documented edge taper about -10 dB"
    np.testing.assert_allclose(f.amplitude, f.amplitude[::-1, ::-1])
    with pytest.raises(ConfigError, match="f_over_d"):
        horn(Geometry(), f_over_d=0)


def test_feed_from_files(tmp_path):
    g = Geometry(rows=4, cols=3)
    amp = np.arange(12, dtype=float).reshape(4, 3) + 1
    np.save(tmp_path / "a.npy", amp)
    np.savetxt(tmp_path / "p.csv", np.full((4, 3), 0.5), delimiter=",")
    f = from_files(g, tmp_path / "a.npy", tmp_path / "p.csv")
    np.testing.assert_allclose(f.amplitude, amp / 12)
    np.testing.assert_allclose(f.phase_rad, 0.5)

    np.savetxt(tmp_path / "wrong.csv", np.ones((3, 3)), delimiter=",")
    with pytest.raises(ConfigError, match=r"wrong.csv.*shape \(3, 3\).*\(4, 3\)"):
        from_files(g, tmp_path / "wrong.csv", tmp_path / "p.csv")
    bad = np.ones((4, 3))
    bad[1, 1] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    with pytest.raises(ConfigError, match="nan.npy.*non-finite"):
        from_files(g, tmp_path / "nan.npy", tmp_path / "p.csv")
    (tmp_path / "junk.csv").write_text("a,b\nc,d\n")
    with pytest.raises(ConfigError, match="junk.csv.*cannot be read"):
        from_files(g, tmp_path / "junk.csv", tmp_path / "p.csv")
    with pytest.raises(ConfigError, match="missing.npy.*cannot be read"):
        from_files(g, tmp_path / "missing.npy", tmp_path / "p.csv")


def test_check_table_rejects_bad_tables(horn_surface):
    with pytest.raises(ConfigError, match="shape"):
        horn_surface.check_table(np.zeros((16, 15)))
    with pytest.raises(ConfigError, match="0..1"):
        horn_surface.check_table(np.full((16, 16), 2))
    assert horn_surface.check_table(np.ones((16, 16))).dtype == np.uint8
