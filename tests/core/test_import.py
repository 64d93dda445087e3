"""``anc paths import``: every format gives the same set, resampling and trimming keep the
physics (delays, in-band response), truncation is reported, bad input gets one clear error.

The measured "room" is synthetic and built here, at 8 kHz: one reference source and two
control speakers, each heard by three mics, each response a direct sound at an explicit
onset (a multiple of 4, so it lands on a 2 kHz sample) followed by an exponentially
decaying noise tail that starts 8 samples later.
"""

import json
import re

import h5py
import numpy as np
import pytest
import scipy.io
import sofar
import soundfile
from scipy import signal

from anc_core import cli, importer, paths

FS0, N0 = 8000, 800
P_ONSETS = (80, 88, 92)  # reference source -> mics 0, 1, 2
S_ONSETS = ((8, 12, 16), (16, 12, 8))  # speaker l -> mics 0, 1, 2
MATLAB_HEADER = (b'MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 '
                 b'2024 HDF5 schema 1.00 .')


def _source(rng, onsets, amps, tau, tail_amp):
    h = np.zeros((len(onsets), N0))
    n = np.arange(N0)
    for c, (n0, a) in enumerate(zip(onsets, amps, strict=True)):
        h[c, n0] = a
        tail = n >= n0 + 8
        h[c, tail] = tail_amp * rng.uniform(-1, 1, tail.sum()) * np.exp(-(n[tail] - n0) / tau)
    assert np.abs(h).max() < 1  # fits PCM without clipping
    return h  # (mics, taps)


def _write_mat73(path, arrays):
    """A MATLAB v7.3 file: HDF5 after a 512-byte header, arrays stored column-major."""
    with h5py.File(path, 'w', userblock_size=512) as f:
        for name, a in arrays.items():  # a: the MATLAB shape (taps, mics)
            ds = f.create_dataset(name, data=a.T)  # h5py sees it transposed
            ds.attrs['MATLAB_class'] = np.bytes_('double')
    with open(path, 'r+b') as f:
        f.write(MATLAB_HEADER.ljust(116, b' ') + b'\0' * 8 + b'\x00\x02IM')


def _write_sofa(path, hs, delay=None):
    s = sofar.Sofa('GeneralFIR')
    s.Data_IR = np.stack(hs)  # (M, R, N): measurement m = source m, receivers = mics
    s.Data_SamplingRate = FS0
    s.Data_Delay = np.zeros((1, hs[0].shape[0])) if delay is None else delay
    sofar.write_sofa(str(path), s)


@pytest.fixture(scope='module')
def room(tmp_path_factory):
    d = tmp_path_factory.mktemp('room')
    rng = np.random.default_rng(7)
    h = {'p': _source(rng, P_ONSETS, (0.6, 0.5, 0.7), 40.0, 0.3),
         's0': _source(rng, S_ONSETS[0], (0.9, 0.6, 0.5), 10.0, 0.1),
         's1': _source(rng, S_ONSETS[1], (0.5, 0.6, 0.9), 10.0, 0.1)}
    srcs = {}
    for name, a in h.items():
        np.save(d / f'{name}.npy', a)  # (mics, taps)
        np.save(d / f'{name}_T.npy', a.T)  # (taps, mics)
        soundfile.write(d / f'{name}.wav', a.T, FS0, subtype='FLOAT')
        soundfile.write(d / f'{name}.flac', a.T, FS0, subtype='PCM_24')
    scipy.io.savemat(d / 'room.mat', {k: a.T for k, a in h.items()} | {'txt': 'hello'})
    _write_mat73(d / 'room73.mat', {k: a.T for k, a in h.items()})
    _write_sofa(d / 'room.sofa', [h['p'], h['s0'], h['s1']])
    e = sofar.Sofa('GeneralFIR-E')
    e.Data_IR = np.stack([h['p'], h['s0'], h['s1']], axis=-1)[None]  # (1, R, N, E)
    e.Data_SamplingRate = FS0
    e.Data_Delay = np.zeros((1, 3, 3))
    sofar.write_sofa(str(d / 'room_e.sofa'), e)
    # The same IRs, each receiver shifted earlier by its Data.Delay.
    delay = np.array([[4, 8, 0]])
    shifted = [np.stack([np.pad(row[dl:], (0, dl)) for row, dl in zip(a, delay[0], strict=True)])
               for a in (h['p'], h['s0'], h['s1'])]
    _write_sofa(d / 'delayed.sofa', shifted, delay)
    npy = [str(d / f'{k}.npy') for k in h]
    srcs = {
        'npy': (npy, ['--source-fs', '8000']),
        'npy-taps,mics': ([str(d / f'{k}_T.npy') for k in h],
                          ['--source-fs', '8000', '--layout', 'taps,mics']),
        'npy-mics,taps': (npy, ['--source-fs', '8000', '--layout', 'mics,taps']),
        'npy-longer-axis': ([str(d / f'{k}_T.npy') for k in h], ['--source-fs', '8000']),
        'wav': ([str(d / f'{k}.wav') for k in h], []),
        'flac': ([str(d / f'{k}.flac') for k in h], []),
        'mat-v5': ([f'{d / "room.mat"}:{k}' for k in h], ['--source-fs', '8000']),
        'mat-v7.3': ([f'{d / "room73.mat"}:{k}' for k in h], ['--source-fs', '8000']),
        # --layout names MATLAB's shape for v5 and v7.3 alike (h5py's view is transposed)
        'mat-v5-layout': ([f'{d / "room.mat"}:{k}' for k in h],
                          ['--source-fs', '8000', '--layout', 'taps,mics']),
        'mat-v7.3-layout': ([f'{d / "room73.mat"}:{k}' for k in h],
                            ['--source-fs', '8000', '--layout', 'taps,mics']),
        'sofa': ([f'{d / "room.sofa"}:{m}' for m in range(3)], []),
        'sofa-e': ([f'{d / "room_e.sofa"}:{e}' for e in range(3)], []),
        'sofa-data-delay': ([f'{d / "delayed.sofa"}:{m}' for m in range(3)], []),
    }
    return {'dir': d, 'h': h, 'srcs': srcs}


def _argv(out, srcs, *extra, fs=2000, Lp=64, Ls=16, mics='0,2'):
    (p, s0, s1), opts = srcs
    argv = ['paths', 'import', '--out', str(out), '--fs', str(fs), '--Lp', str(Lp),
            '--Ls', str(Ls), '--primary', p, '--secondary', s0, s1, *opts, *extra]
    return argv + (['--mics', mics] if mics else [])


def _import(tmp_path, srcs, *extra, name='set', **kw):
    out = tmp_path / f'{name}.npz'
    assert cli.main(_argv(out, srcs, *extra, **kw)) == 0
    return paths.load(out)


TOL = {'wav': 1e-6, 'flac': 1e-5}  # float32 and 24-bit rounding, relative to the peak


@pytest.mark.parametrize('fmt', ['npy-taps,mics', 'npy-mics,taps', 'npy-longer-axis', 'wav',
                                 'flac', 'mat-v5', 'mat-v7.3', 'mat-v5-layout',
                                 'mat-v7.3-layout', 'sofa', 'sofa-e', 'sofa-data-delay'])
def test_every_format_imports_the_same_set(room, tmp_path, fmt):
    ref = _import(tmp_path, room['srcs']['npy'], name='ref')
    ps = _import(tmp_path, room['srcs'][fmt])
    assert ps.primary.shape == (2, 1, 64) and ps.secondary.shape == (2, 2, 16)
    tol = TOL.get(fmt, 1e-12)
    for a, b in ((ps.primary, ref.primary), (ps.secondary, ref.secondary)):
        np.testing.assert_allclose(a, b, rtol=0, atol=tol * np.abs(b).max())


def test_paths_are_oriented_and_keep_their_delays(room, tmp_path):
    ps = _import(tmp_path, room['srcs']['npy'])
    mics = (0, 2)
    dl = ps.direct_delays()
    for k, c in enumerate(mics):  # 8 kHz -> 2 kHz: every onset / 4
        assert dl['primary'][k, 0] == P_ONSETS[c] // 4
        for l in range(2):  # secondary[k, l] = speaker l -> mic k
            assert dl['secondary'][k, l] == S_ONSETS[l][c] // 4
    assert ps.meta['error_mics'] == [0, 2] and ps.meta['kind'] == 'measured'
    # The mic order follows --mics; the speaker order follows --secondary.
    flipped = _import(tmp_path, room['srcs']['npy'], mics='2,0', name='flipped')
    np.testing.assert_array_equal(flipped.primary, ps.primary[::-1])
    np.testing.assert_array_equal(flipped.secondary, ps.secondary[::-1])
    # Every mic by default: K = 3 needs three speakers (speaker 3 is speaker 1 again).
    (p, s0, s1), opts = room['srcs']['npy']
    out = tmp_path / 'all.npz'
    assert cli.main(['paths', 'import', '--out', str(out), '--fs', '2000', '--Lp', '64',
                     '--Ls', '16', '--primary', p, '--secondary', s0, s1, s0, *opts]) == 0
    full = paths.load(out)
    assert full.K == 3 and full.meta['error_mics'] == [0, 1, 2]
    np.testing.assert_array_equal(full.primary[[0, 2]], ps.primary)


def test_pure_delay_stays_a_unit_delay_after_resampling(tmp_path):
    d = np.zeros((3, 400))
    d[:, 40] = 1.0  # 40 samples at 8 kHz = 5 ms
    s = np.zeros((3, 400))
    s[:, 8] = 1.0
    for name, a in (('p', d), ('s0', s), ('s1', s)):
        np.save(tmp_path / f'{name}.npy', a)
    srcs = ([str(tmp_path / f'{n}.npy') for n in ('p', 's0', 's1')], ['--source-fs', '8000'])
    ps = _import(tmp_path, srcs)
    assert np.all(ps.direct_delays()['primary'] == 10)  # 5 ms at 2 kHz
    assert np.all(ps.direct_delays()['secondary'] == 2)
    assert np.all(np.argmax(np.abs(ps.primary), axis=-1) == 10)
    np.testing.assert_allclose(ps.primary[..., 10], 1.0, atol=0.02)  # the gain is kept
    rest = np.delete(ps.primary, 10, axis=-1)
    assert np.abs(rest).max() < 0.02


def test_resampling_keeps_the_in_band_magnitude_response(room, tmp_path):
    ps = _import(tmp_path, room['srcs']['npy'], Lp=N0 // 4, Ls=N0 // 4)
    f = np.linspace(0, 0.8 * 1000, 256)  # up to 0.8 * the new Nyquist
    for k, c in enumerate((0, 2)):
        pairs = [(room['h']['p'][c], ps.primary[k, 0])]
        pairs += [(room['h'][f's{l}'][c], ps.secondary[k, l]) for l in range(2)]
        for h8k, h2k in pairs:
            _, H0 = signal.freqz(h8k, worN=f, fs=FS0)
            _, H1 = signal.freqz(h2k, worN=f, fs=2000)
            err = np.abs(20 * np.log10(np.abs(H1) / np.abs(H0)))
            assert err.max() < 0.5, err.max()


def test_trim_common_delay_removes_the_smallest_onset_from_every_path(room, tmp_path):
    full = _import(tmp_path, room['srcs']['npy'], name='full')
    trim = _import(tmp_path, room['srcs']['npy'], '--trim-common-delay', name='trim')
    dl_full, dl_trim = full.direct_delays(), trim.direct_delays()
    t = min(int(dl_full['primary'].min()), int(dl_full['secondary'].min()))
    assert t == 2 and trim.meta['trim_samples'] == t  # speaker 1 -> mic 0, 8 / 4
    for kind in ('primary', 'secondary'):
        np.testing.assert_array_equal(dl_trim[kind], dl_full[kind] - t)  # relative delays
        a, b = getattr(trim, kind), getattr(full, kind)
        np.testing.assert_allclose(a[..., :-t], b[..., t:], rtol=0, atol=1e-12)
    assert full.meta['trim_samples'] == 0


def test_truncation_energy_is_reported_and_warned_under_90_percent(room, tmp_path, capsys):
    (p, s0, s1), _ = room['srcs']['npy']
    cfg = importer.ImportConfig(fs=FS0, Lp=100, Ls=64, mics=(0, 2), source_fs=FS0)
    rep = importer.import_paths([p], [s0, s1], cfg)
    h = room['h']
    low = 0
    for k, c in enumerate((0, 2)):  # no resampling: the kept fraction of the data itself
        hp = h['p'][c]
        want = np.sum(hp[:100] ** 2) / np.sum(hp ** 2)
        assert rep.energy_kept['primary'][k, 0] == pytest.approx(want, rel=1e-9)
        low += want < 0.9
        for l in range(2):
            hs = h[f's{l}'][c]
            want = np.sum(hs[:64] ** 2) / np.sum(hs ** 2)
            assert rep.energy_kept['secondary'][k, l] == pytest.approx(want, rel=1e-9)
            low += want < 0.9
    assert 0 < low < 6 and len(rep.warnings) == low
    assert rep.paths.meta['energy_kept']['primary'] == np.round(
        rep.energy_kept['primary'], 6).tolist()
    out = tmp_path / 'short.npz'
    assert cli.main(_argv(out, room['srcs']['npy'], fs=FS0, Lp=100, Ls=64)) == 0
    cap = capsys.readouterr()
    warned = [ln for ln in cap.err.splitlines() if ln.startswith('anc: warning:')]
    assert len(warned) == low and all('%' in w for w in warned)
    assert cap.out.count('energy kept') == 6  # one line per path


def test_import_round_trips_and_shows_like_a_builtin(room, tmp_path, capsys):
    (p, s0, s1), _ = room['srcs']['wav']
    out = tmp_path / 'measured.npz'
    cfg = importer.ImportConfig(fs=2000, Lp=64, Ls=16, mics=(0, 2), licence='CC-BY-4.0',
                                source='synthetic test room')
    rep = importer.import_to_file(out, [p], [s0, s1], cfg)
    back = paths.load(out)
    np.testing.assert_array_equal(back.primary, rep.paths.primary)
    np.testing.assert_array_equal(back.secondary, rep.paths.secondary)
    assert back.meta == rep.paths.meta and back.digest() == rep.paths.digest()
    m = back.meta
    assert m['name'] == 'measured' and m['licence'] == 'CC-BY-4.0'
    assert [s['spec'] for s in m['sources']['secondary']] == [s0, s1]
    assert m['sources']['primary'][0]['fs'] == FS0 and m['sources']['primary'][0]['length'] == N0
    assert m['resampling'] == [{'from': FS0, 'to': 2000, 'up': 1, 'down': 4, 'gain': 4.0,
                                'method': 'scipy.signal.resample_poly'}]
    assert m['importer']['version'] == importer.IMPORTER_VERSION
    capsys.readouterr()
    assert cli.main(['paths', 'show', str(out)]) == 0
    text = capsys.readouterr().out
    assert 'causality: primary direct sound after' in text
    line = text.split('  meta: ', 1)[1].splitlines()[0]
    flat, _, nested = line.partition(' (+ ')  # nested records are shown by name
    assert json.loads(flat)['kind'] == 'measured'
    assert 'error_mics' in nested and 'sources' in nested


def _bad_files(d):
    (d / 'x.txt').write_text('1 2 3')
    (d / 'garbage.wav').write_bytes(b'not a wav file' * 10)
    (d / 'empty.npy').write_bytes(b'')
    soundfile.write(d / 'silent.wav', np.zeros((0, 3)), FS0, subtype='FLOAT')
    np.save(d / 'two.npy', np.ones((2, 50)))
    bad = np.ones((3, 50))
    bad[1, 7] = np.nan
    np.save(d / 'nan.npy', bad)
    np.save(d / 'zerolen.npy', np.zeros((3, 0)))
    np.save(d / 'zeros.npy', np.zeros((3, 50)))
    np.save(d / 'square.npy', np.ones((3, 3)))
    np.save(d / 'complex.npy', np.ones((3, 50), dtype=complex))


# (case, [primary], [secondary], extra options, what stderr must say)
FS = ['--source-fs', '8000']
M02 = ['--mics', '0,2']
NPY = FS + M02
ERRORS = [
    ('missing-file', ['nope.wav'], ['s0.wav', 's1.wav'], M02, ['nope.wav', 'not found']),
    ('mat-missing-variable', ['room.mat:q'], ['room.mat:s0', 'room.mat:s1'], NPY,
     ['room.mat:q', "no variable 'q'", 'the file has p, s0, s1, txt']),
    ('mat73-missing-variable', ['room73.mat:q'], ['room73.mat:s0', 'room73.mat:s1'], NPY,
     ['room73.mat:q', "no variable 'q'", 'the file has p, s0, s1']),
    ('mat-non-numeric', ['room.mat:txt'], ['room.mat:s0', 'room.mat:s1'], NPY,
     ['room.mat:txt', 'not a numeric array']),
    ('mat-no-variable', ['room.mat'], ['room.mat:s0', 'room.mat:s1'], NPY,
     ['room.mat', 'missing :VARIABLE']),
    ('sofa-no-index', ['room.sofa'], ['room.sofa:1', 'room.sofa:2'], M02,
     ['room.sofa', 'missing :INDEX']),
    ('sofa-index-out-of-range', ['room.sofa:7'], ['room.sofa:1', 'room.sofa:2'], M02,
     ['room.sofa:7', 'out of range', 'M = 3']),
    ('sofa-index-not-integer', ['room.sofa:x'], ['room.sofa:1', 'room.sofa:2'], M02,
     ['room.sofa:x', 'INDEX must be an integer']),
    ('sofa-emitter-out-of-range', ['room_e.sofa:5'], ['room_e.sofa:1', 'room_e.sofa:2'], M02,
     ['room_e.sofa:5', 'emitter index 5 out of range', 'E = 3']),
    ('unknown-extension', ['x.txt'], ['s0.wav', 's1.wav'], M02, ['x.txt', 'unknown format']),
    ('key-on-a-wav', ['p.wav:0'], ['s0.wav', 's1.wav'], M02, ['p.wav:0', 'takes no']),
    ('unreadable-file', ['garbage.wav'], ['s0.wav', 's1.wav'], M02,
     ['garbage.wav', 'not a readable WAV file']),
    ('empty-file', ['empty.npy'], ['s0.npy', 's1.npy'], NPY, ['empty.npy', 'empty file']),
    ('zero-frames', ['silent.wav'], ['s0.wav', 's1.wav'], M02,
     ['silent.wav', 'zero-length']),
    ('zero-length-array', ['zerolen.npy'], ['s0.npy', 's1.npy'], NPY,
     ['zerolen.npy', 'zero-length']),
    ('all-zero-response', ['p.npy'], ['s0.npy', 'zeros.npy'], NPY,
     ['zeros.npy', 'all zero']),
    ('nan', ['p.npy'], ['nan.npy', 's1.npy'], NPY, ['nan.npy', '1 non-finite']),
    ('complex', ['complex.npy'], ['s0.npy', 's1.npy'], NPY, ['complex.npy', 'real']),
    ('square-array', ['square.npy'], ['s0.npy', 's1.npy'], NPY, ['square.npy', '--layout']),
    ('fewer-channels-than-mics', ['p.npy'], ['s0.npy', 's1.npy'], FS + ['--mics', '0,3'],
     ['p.npy', 'has 3 mic channels', 'channel 3']),
    ('different-mic-counts', ['p.npy'], ['s0.npy', 'two.npy'], FS + ['--mics', '0,1'],
     ['two.npy', 'has 2 mic channels', 'p.npy has 3']),
    ('no-source-fs', ['p.npy'], ['s0.npy', 's1.npy'], M02, ['p.npy', '--source-fs']),
    ('source-fs-conflicts', ['p.wav'], ['s0.wav', 's1.wav'], M02 + ['--source-fs', '16000'],
     ['p.wav', 'conflicts', '8000 Hz']),
    ('upsampling-above-64', ['p.npy'], ['s0.npy', 's1.npy'], M02 + ['--source-fs', '20'],
     ['p.npy', 'ratio of 100', 'above 64']),
    ('rate-zero', ['p.npy'], ['s0.npy', 's1.npy'], ['--source-fs=0'], ['positive finite']),
    ('rate-negative', ['p.npy'], ['s0.npy', 's1.npy'], ['--source-fs=-8000'],
     ['positive finite']),
    ('rate-inf', ['p.npy'], ['s0.npy', 's1.npy'], ['--source-fs=inf'], ['positive finite']),
    ('rate-fractional', ['p.npy'], ['s0.npy', 's1.npy'], ['--source-fs', '8000.5'],
     ['whole number']),
    ('secondary-count-all-mics', ['p.npy'], ['s0.npy', 's1.npy'], FS,
     ['2 secondary source(s)', 'K = 3']),
    ('secondary-count-mics', ['p.npy'], ['s0.npy', 's1.npy'], FS + ['--mics', '0,1,2'],
     ['2 secondary source(s)', 'K = 3']),
    ('direct-sound-truncated', ['p.npy'], ['s0.npy', 's1.npy'], NPY + ['--Lp', '21'],
     ['ref 1 -> mic 2 [channel 2 of', 'p.npy', 'Lp = 21', 'cuts off its direct sound']),
    ('acausal', ['s0.npy'], ['p.npy', 's1.npy'], NPY + ['--Ls', '32'],
     ['acausal', 's0.npy', 'p.npy']),
]


@pytest.mark.parametrize('case, prim, sec, extra, says', ERRORS, ids=[e[0] for e in ERRORS])
def test_bad_input_gets_one_clear_error(room, tmp_path, capsys, case, prim, sec, extra, says):
    d = room['dir']
    if not (d / 'x.txt').exists():
        _bad_files(d)
    argv = ['paths', 'import', '--out', str(tmp_path / 'out.npz'), '--fs', '2000', '--Lp',
            '64', '--Ls', '16', '--primary', *[str(d / s) for s in prim],
            '--secondary', *[str(d / s) for s in sec], *extra]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith('anc: error: ') and 'Traceback' not in err
    for s in says:
        assert s in err, (s, err)
    if case == 'acausal':  # both delays are named
        m = re.search(r'at (\d+) samples, not after .* at (\d+) samples', err)
        assert (int(m[1]), int(m[2])) == (S_ONSETS[0][0] // 4, P_ONSETS[2] // 4)
    assert not (tmp_path / 'out.npz').exists()


def test_existing_out_is_refused_before_any_work(tmp_path, capsys):
    out = tmp_path / 'taken.npz'
    out.write_bytes(b'keep me')
    argv = ['paths', 'import', '--out', str(out), '--fs', '2000', '--Lp', '64', '--Ls', '16',
            '--primary', str(tmp_path / 'nope.wav'), '--secondary', str(tmp_path / 'a.wav')]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert 'taken.npz' in err and 'already exists' in err and 'not found' not in err
    assert out.read_bytes() == b'keep me'


@pytest.mark.parametrize('opt, value, says', [
    ('--fs', 'abc', 'not an integer'),
    ('--fs', '0', 'positive integer'),
    ('--Lp', '1.5', 'not an integer'),
    ('--mics', '0,0', 'repeated'),
    ('--mics', 'a,b', 'comma-separated'),
    ('--mics', '-1', '>= 0'),
    ('--source-fs', 'fast', 'not a number'),
    ('--layout', 'rows', 'invalid choice'),
])
def test_argument_errors_exit_2_with_a_message(tmp_path, capsys, opt, value, says):
    args = {'--out': str(tmp_path / 'o.npz'), '--fs': '2000', '--Lp': '64', '--Ls': '16'}
    args[opt] = value
    argv = ['paths', 'import', '--primary', 'p.npy', '--secondary', 's.npy']
    argv += [f'{k}={v}' for k, v in args.items()]
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert opt in err and says in err and 'Traceback' not in err

