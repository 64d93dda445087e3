import json

import numpy as np
import pytest

from anc_core import paths, pathsets
from anc_core.paths import PathSet, PathSetError


def test_room_matches_the_paper_setup(room):
    assert room.fs == 2000
    assert room.primary.shape == (2, 1, 128)
    assert room.secondary.shape == (2, 2, 32)


def test_fractional_delay_offset_removed(room):
    # Speaker k is 0.10 m from mic k: 0.58 samples at 2 kHz, the other 0.32 m: 1.8 samples.
    # Without the fix pyroomacoustics puts every direct sound about 40 samples later.
    onset = room.direct_delays()['secondary']
    assert onset[0, 0] <= 1 and onset[1, 1] <= 1
    assert 1 <= onset[0, 1] <= 3 and 1 <= onset[1, 0] <= 3
    assert room.direct_delays()['primary'].max() < 20


def test_primary_paths_are_causal_and_later_than_secondary(room):
    for name in ('room', 'room-moved', 'room-far', 'room-far-moved'):
        ps = pathsets.builtin(name)
        d = ps.direct_delays()
        assert d['primary'].min() > d['secondary'].max() + 3
        # No energy before the direct sound beyond the band-limited onset of a fractional
        # delay (a zero-phase high-pass would put energy there).
        assert np.all(paths.precursor_energy_db(ps) < -30)


def test_room_far_leaves_a_causality_margin_of_16_samples(room):
    for name in ('room-far', 'room-far-moved'):
        ps = pathsets.builtin(name)
        d = ps.direct_delays()
        assert d['primary'].min() >= d['secondary'].max() + 16
        # The same room and speakers: the secondary paths are room's.
        np.testing.assert_array_equal(ps.secondary, room.secondary)
    far, moved = pathsets.builtin('room-far'), pathsets.builtin('room-far-moved')
    assert not np.allclose(far.primary, moved.primary)


def test_pyroomacoustics_settings_restored():
    import pyroomacoustics as pra
    pathsets._CACHE.clear()
    before = pra.constants.get('rir_hpf_enable')
    pathsets.builtin('room')
    assert pra.constants.get('rir_hpf_enable') == before


def test_decentralized_stability_margin_positive(room, freefield):
    assert paths.stability_margin(room)['min_real_eig'] > 0
    assert paths.stability_margin(freefield)['min_real_eig'] > 0
    # swapping the speakers (each far from its own mic) makes decentralized control unstable
    swapped = PathSet(room.primary, room.secondary[:, ::-1], room.fs)
    assert paths.stability_margin(swapped)['min_real_eig'] < 0


def test_room_moved_changes_only_the_primary_paths(room):
    moved = pathsets.builtin('room-moved')
    np.testing.assert_array_equal(moved.secondary, room.secondary)
    assert not np.allclose(moved.primary, room.primary)


def test_freefield_is_pure_delays(freefield):
    nz = np.count_nonzero(freefield.primary, axis=-1)
    assert np.all(nz == 1)
    assert np.all(np.count_nonzero(freefield.secondary, axis=-1) == 1)


def test_seed_jitters_positions():
    a = pathsets.builtin('room', seed=1)
    b = pathsets.builtin('room', seed=2)
    assert a.digest() != b.digest()
    assert pathsets.builtin('room', seed=1) is a


def test_save_load_round_trip(tmp_path, room):
    f = room.save(tmp_path / 'room.npz')
    back = paths.load(f)
    assert back.digest() == room.digest()
    assert back.meta['rt60_s'] == 0.35
    assert pathsets.resolve(str(f), fs=2000).digest() == room.digest()


def test_two_dimensional_primary_accepted():
    ps = PathSet(np.ones((2, 8)), np.ones((2, 2, 4)), 2000)
    assert ps.primary.shape == (2, 1, 8)


def _write(tmp_path, **arrays):
    f = tmp_path / 'bad.npz'
    with open(f, 'wb') as fh:
        np.savez(fh, **arrays)
    return f


GOOD = dict(primary=np.ones((2, 1, 8)), secondary=np.ones((2, 2, 4)), fs=np.int64(2000))


@pytest.mark.parametrize('change, message', [
    (dict(primary=np.ones((3, 1, 8))), 'K = 3'),
    (dict(secondary=np.ones((2, 4))), 'secondary must have shape'),
    (dict(primary=np.ones((2, 1, 0))), 'positive'),
    (dict(secondary=np.full((2, 2, 4), np.nan)), 'non-finite'),
    (dict(primary=np.array([[[1.0, np.inf]], [[1.0, 0.0]]])), 'non-finite'),
    (dict(fs=np.int64(-5)), 'fs must be a positive integer'),
    (dict(fs=np.int64(0)), 'fs must be a positive integer'),
    (dict(fs=np.array([1, 2])), 'fs must be a scalar'),
    (dict(meta=np.array('{not json')), 'meta is not valid JSON'),
    (dict(secondary=np.zeros((2, 2, 4))), 'all zero'),
])
def test_bad_path_files_give_clear_errors(tmp_path, change, message):
    f = _write(tmp_path, **{**GOOD, **change})
    with pytest.raises(PathSetError, match=message):
        paths.load(f)


def test_missing_arrays_named(tmp_path):
    f = _write(tmp_path, primary=GOOD['primary'])
    with pytest.raises(PathSetError, match=r"missing arrays \['fs', 'secondary'\]"):
        paths.load(f)


def test_corrupt_and_missing_files(tmp_path):
    junk = tmp_path / 'junk.npz'
    junk.write_bytes(b'this is not a zip archive')
    with pytest.raises(PathSetError, match='not a readable'):
        paths.load(junk)
    with pytest.raises(PathSetError, match='not found'):
        paths.load(tmp_path / 'nope.npz')
    with pytest.raises(PathSetError, match='unknown path set'):
        pathsets.resolve('kitchen')


def test_fs_mismatch(tmp_path):
    f = _write(tmp_path, **GOOD)
    with pytest.raises(PathSetError, match='fs mismatch'):
        paths.load(f, fs=8000)


def test_describe_reports_margin_and_causality(room):
    text = paths.describe(room)
    assert 'stability margin' in text and 'DCFxLMS can converge' in text
    assert 'causality: primary direct sound after' in text
    json.dumps(room.meta)  # meta stays JSON-serialisable


def test_the_reference_count_is_the_primary_paths_second_axis():
    """A path set's R is its number of references (primary (K, R, Lp)), not its length."""
    import numpy as np

    from anc_core.paths import PathSet
    rng = np.random.default_rng(0)
    ps = PathSet(0.1 * rng.standard_normal((2, 3, 50)), 0.1 * rng.standard_normal((2, 2, 40)),
                 2000)
    assert (ps.K, ps.R, ps.Lp, ps.Ls) == (2, 3, 50, 40)


def test_the_free_field_has_the_spherical_spreading_of_its_layout():
    """Every free-field path is one tap of gain 1/(4 pi r) at the delay r / c of its
    source-to-mic distance (the layout in the set's metadata)."""
    ps = pathsets.builtin('freefield')
    mics, spk = np.array(ps.meta['mics']), np.array(ps.meta['speakers'])
    src = np.array(ps.meta['primary_source'])
    for k in range(ps.K):
        for h, pos in [(ps.primary[k, 0], src)] + [(ps.secondary[k, l], spk[l])
                                                     for l in range(ps.K)]:
            r = np.linalg.norm(mics[k] - pos)
            assert np.count_nonzero(h) == 1
            assert h.max() == pytest.approx(1 / (4 * np.pi * r), rel=1e-3)
            assert int(np.argmax(h)) == round(r / paths.SPEED_OF_SOUND * ps.fs)


def test_describe_names_the_set_by_the_first_16_hex_digits_of_its_sha256(room):
    first = paths.describe(room).splitlines()[0]
    assert first.split('sha256 ')[1].split()[0] == room.digest()[:16]


def test_a_built_in_set_is_read_back_from_the_disk_cache(tmp_path, monkeypatch):
    """A built set is kept under the cache directory and, in a new process (an empty
    in-memory cache), read from there rather than built again."""
    monkeypatch.setenv('ANC_CACHE_DIR', str(tmp_path))
    monkeypatch.setattr(pathsets, '_CACHE', {})
    built = pathsets.builtin('freefield')
    (f,) = (tmp_path / 'paths').glob('freefield-*.npz')
    PathSet(2 * built.primary, built.secondary, built.fs, dict(built.meta)).save(f)
    monkeypatch.setattr(pathsets, '_CACHE', {})
    again = pathsets.builtin('freefield')
    np.testing.assert_array_equal(again.primary, 2 * built.primary)


def test_the_path_set_figure_shows_each_kind_of_path_in_its_panel(room, tmp_path,
                                                                  monkeypatch):
    """`anc paths show --png`: impulse responses above (primary left, secondary right,
    labelled by sample), magnitude responses below (labelled by frequency), one line per
    path in each panel."""
    from matplotlib.figure import Figure
    seen = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, 'savefig', lambda fig, *a, **k: (seen.append(fig),
                                                                  save(fig, *a, **k)))
    assert paths.plot(room, tmp_path / 'p.png').is_file()
    (fig,) = seen
    axes = fig.get_axes()
    assert len(axes) == 6  # the room records its geometry: a layout column on the right
    (p_ir, s_ir, top), (p_mag, s_mag, side) = axes[:3], axes[3:]
    assert top.get_title() == 'layout from above' and side.get_title() == 'layout from the side'
    axes = [p_ir, s_ir, p_mag, s_mag]
    assert p_ir.get_title() == 'primary impulse responses'
    assert s_ir.get_title().startswith('secondary impulse responses')
    assert [len(a.get_lines()) for a in axes] == [room.K * room.R, room.K * room.K,
                                                  room.K * room.R, room.K * room.K]
    assert p_ir.get_xlabel() == s_ir.get_xlabel() == 'sample'
    assert p_mag.get_xlabel() == s_mag.get_xlabel() == 'frequency (Hz)'
    assert len(s_ir.get_lines()[0].get_xdata()) == room.Ls


def test_a_channel_is_named_by_the_mic_number_the_reports_use(room):
    """Channel k of a set is its mic/speaker k + 1, as in the reports' 'mic 1', 'mic 2'."""
    for k in range(room.K):
        ch = room.channel(k)
        assert ch.name == f'{room.name}[ch{k + 1}]' and ch.K == 1
        assert np.array_equal(ch.secondary[0, 0], room.secondary[k, k])


@pytest.mark.parametrize('name,K,R', [('cabin4', 4, 1), ('cabin8', 8, 1), ('cabin8-r2', 8, 2)])
def test_cabin_sets_are_causal_with_tails_kept(name, K, R):
    ps = pathsets.builtin(name)
    assert (ps.K, ps.R, ps.fs) == (K, R, 2000)
    d = ps.direct_delays()
    # Every primary direct sound arrives after every secondary one, own or across seats.
    assert d['primary'].min() > d['secondary'].max()
    assert np.all(np.diagonal(d['secondary']) <= 1)  # the headrest speaker at its ear
    assert np.all(paths.precursor_energy_db(ps) < -25)
    # The truncation leaves out little: measured on the full responses at build time.
    tail = ps.meta['tail_db']
    assert tail['primary_max'] < -50 and tail['secondary_max'] < -15
    assert tail['secondary_own_max'] < -30
    # Mean own-path energy 1 (the common gain), crosstalk below it.
    own = np.sum(ps.secondary[np.arange(K), np.arange(K)] ** 2, axis=-1)
    assert np.mean(own) == pytest.approx(1.0)
    cross = np.sum(ps.secondary ** 2, axis=-1)[~np.eye(K, dtype=bool)]
    assert cross.max() < own.min()
    # In the band of the loudspeakers a decentralized controller has a stability margin.
    assert paths.stability_margin(ps)['in_band_normalized'] > 0
    assert len(ps.meta['seats']) == K and len(ps.meta['mics']) == K


def test_cabin_variants_change_only_what_they_say():
    c8, r2, moved = (pathsets.builtin(n) for n in ('cabin8', 'cabin8-r2', 'cabin8-moved'))
    # A second source (road) adds a reference; the engine's paths stay as they are.
    np.testing.assert_allclose(r2.primary[:, 0], c8.primary[:, 0], atol=1e-12)
    np.testing.assert_array_equal(r2.secondary, c8.secondary)
    assert np.sum(r2.primary[:, 1] ** 2) > 0.1 * np.sum(r2.primary[:, 0] ** 2)
    np.testing.assert_array_equal(moved.secondary, c8.secondary)
    assert not np.allclose(moved.primary, c8.primary)
    # Two speakers per seat: more crosstalk than one per seat (the nearest other path).
    c4 = pathsets.builtin('cabin4')

    def nearest_cross_db(ps):
        e = np.sum(ps.secondary ** 2, axis=-1)
        own = np.diagonal(e)[:, None]
        return 10 * np.log10(np.max(np.where(np.eye(ps.K, dtype=bool), 0, e) / own))

    assert nearest_cross_db(c8) > nearest_cross_db(c4) + 3
    # Another seat (jitter): the same shapes, positions within 5 cm, other paths.
    j = pathsets.resolve('cabin8~3')
    assert j.secondary.shape == c8.secondary.shape
    moved_by = np.abs(np.array(j.meta['mics']) - np.array(c8.meta['mics']))
    assert 0 < moved_by.max() <= 0.05 + 1e-9
    assert not np.allclose(j.secondary, c8.secondary)


def test_paths_show_draws_the_cabin_layout(tmp_path, monkeypatch):
    from matplotlib.figure import Figure
    seen = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, 'savefig', lambda fig, *a, **k: (seen.append(fig),
                                                                  save(fig, *a, **k)))
    ps = pathsets.builtin('cabin8-r2')
    assert paths.plot(ps, tmp_path / 'c.png').is_file()
    top = [a for a in seen[0].get_axes() if a.get_title() == 'layout from above'][0]
    # Loudspeakers, microphones and the two primary sources at their recorded x, y.
    spk, mics, src = (c.get_offsets() for c in top.collections)
    np.testing.assert_allclose(mics, np.array(ps.meta['mics'])[:, :2])
    np.testing.assert_allclose(spk, np.array(ps.meta['speakers'])[:, :2])
    assert len(src) == ps.R
