"""Fuzzing of every reader and decoder but the bags (tests/fuzz/test_fuzz_bag.py): the frame
codec (messages and raw CDR bytes), SessionConfig JSON, path-set .npz, checkpoints, WAV,
CLI arguments.

The property for each: a clear error of the reader's own type, or a correct result; never
another exception, a hang (each example under a deadline), or NaN in an output.
``ANC_FUZZ_EXAMPLES`` sets the examples per test (``make fuzz``: 2000 each); the default
keeps ``make test`` short.
"""

import io
import json
import os
import shutil
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from anc_core import noise, paths, pathsets
from anc_core.session import SessionConfig, SessionError

N_EXAMPLES = int(os.environ.get('ANC_FUZZ_EXAMPLES', '40'))
FUZZ = settings(max_examples=N_EXAMPLES, deadline=2000, derandomize=False,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


def flips(data: bytes):
    """A strategy of byte strings derived from ``data``: flips, truncations, insertions."""
    n = len(data)

    @st.composite
    def edit(draw):
        b = bytearray(data)
        kind = draw(st.sampled_from(['flip', 'truncate', 'insert', 'overwrite']))
        if kind == 'flip':
            for _ in range(draw(st.integers(1, 50))):
                i = draw(st.integers(0, n - 1))
                b[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == 'truncate':
            b = b[:draw(st.integers(0, n - 1))]
        elif kind == 'insert':
            i = draw(st.integers(0, n))
            b[i:i] = draw(st.binary(min_size=1, max_size=64))
        else:
            i = draw(st.integers(0, n - 1))
            junk = draw(st.binary(min_size=1, max_size=64))
            b[i:i + len(junk)] = junk
        return bytes(b)
    return edit()


# -- frame codec ---------------------------------------------------------------------------
@FUZZ
@given(enc=st.sampled_from(['32FC1', '64FC1', 'mono8', '', '32FC2']),
       h=st.integers(-1, 5), w=st.integers(-1, 70), step=st.integers(-4, 400),
       big=st.integers(0, 2), data=st.binary(max_size=600),
       special=st.sampled_from([None, np.nan, np.inf, 1e30]))
def test_codec_decodes_or_refuses(enc, h, w, step, big, data, special):
    from sensor_msgs.msg import Image

    from anc_bringup import codec
    if special is not None and len(data) >= 8:
        data = np.full(len(data) // 4, special, dtype=np.float32).tobytes()
    try:
        msg = Image(encoding=enc, height=max(h, 0), width=max(w, 0), step=max(step, 0),
                    is_bigendian=big % 2, data=data)
    except (AssertionError, ValueError, TypeError):
        return  # the message type itself refuses the field
    try:
        a = codec.from_msg(msg, 2, 32, 'drive')
    except codec.CodecError as exc:
        assert str(exc)
        return
    assert a.shape == (2, 32) and np.all(np.isfinite(a))


@FUZZ
@given(K=st.integers(1, 8), N=st.integers(1, 64), first=st.integers(0, 2 ** 40),
       fs=st.sampled_from([2000, 4000, 44100, 48000]), seed=st.integers(0, 2 ** 32 - 1),
       scale=st.floats(1e-6, 1e6), damage=st.sampled_from(
           [None, 'encoding', 'height', 'width', 'step', 'bigendian', 'short', 'nan',
            'channels', 'samples']))
def test_codec_round_trip_of_valid_frames_and_single_damage(K, N, first, fs, seed, scale,
                                                              damage):
    """A valid frame decodes to exactly its float32 values and its sample index; one field
    damaged, it is refused with a CodecError, never decoded into something else."""
    from anc_bringup import codec
    frame = np.random.default_rng(seed).standard_normal((K, N)) * scale
    msg = codec.to_msg(frame, first, fs)
    if damage is None:
        a = codec.from_msg(msg, K, N, 'error')
        np.testing.assert_array_equal(a, frame.astype(np.float32))
        assert codec.sample_index(msg.header.stamp, fs) == first
        return
    want = {'step': f'expected {4 * N} for width {N}', 'short': f'expected {4 * K * N} ',
            'height': f'expected {4 * (K + 1) * N} ',
            'channels': f'{K + 1} channels, expected {K}',
            'samples': f'{N + 1} samples, expected {N}', 'nan': 'NaN'}.get(damage, '')
    if damage in ('channels', 'samples'):  # a well-formed frame of another shape
        msg = codec.to_msg(np.zeros((K + (damage == 'channels'), N + (damage == 'samples'))),
                           first, fs)
    elif damage == 'encoding':
        msg.encoding = '64FC1'
    elif damage == 'height':
        msg.height += 1
    elif damage == 'width':
        msg.width += 1
    elif damage == 'step':
        msg.step += 4
    elif damage == 'bigendian':
        msg.is_bigendian = 1
    elif damage == 'short':
        msg.data = bytes(msg.data)[:-4]
    else:
        raw = bytearray(msg.data)
        raw[:4] = np.float32(np.nan).tobytes()
        msg.data = bytes(raw)
    with pytest.raises(codec.CodecError, match='^error: ') as exc:
        codec.from_msg(msg, K, N, 'error')
    assert want in str(exc.value), (damage, str(exc.value))  # it says what is wrong


@FUZZ
@given(K=st.integers(1, 4), N=st.integers(1, 40), b=st.integers(0, 10 ** 6),
       frame_id=st.text(max_size=40), damage=st.sampled_from(
           [None, 'encoding', 'height', 'width', 'step', 'bigendian', 'short', 'nan',
            'stamp']), seed=st.integers(0, 2 ** 32 - 1))
def test_the_raw_decoder_agrees_with_the_message_decoder(K, N, b, frame_id, damage, seed):
    """decode_cdr (anc_view's raw subscriptions) of a serialized Image gives what
    decode_frame gives of the message: the same frame index and values, or a CodecError
    for the same damage."""
    from rclpy.serialization import serialize_message

    from anc_bringup import codec
    msg = codec.to_msg(np.random.default_rng(seed).standard_normal((K, N)), b * N, 2000,
                       frame_id)
    if damage == 'encoding':
        msg.encoding = '64FC1'
    elif damage in ('height', 'width', 'step'):
        setattr(msg, damage, getattr(msg, damage) + 1)
    elif damage == 'bigendian':
        msg.is_bigendian = 1
    elif damage == 'short':
        msg.data = bytes(msg.data)[:-4]
    elif damage == 'nan':
        raw = bytearray(msg.data)
        raw[-4:] = np.float32(np.inf).tobytes()
        msg.data = bytes(raw)
    elif damage == 'stamp':
        msg.header.stamp.nanosec += 100_000  # between two frame boundaries at 2 kHz
    data = serialize_message(msg)
    try:
        want = codec.decode_frame(msg, K, N, 2000, 'error')
    except codec.CodecError:
        with pytest.raises(codec.CodecError, match='^error: '):
            codec.decode_cdr(data, K, N, 2000, 'error')
        return
    got = codec.decode_cdr(data, K, N, 2000, 'error')
    assert got[0] == want[0]
    np.testing.assert_array_equal(got[1], want[1])


@FUZZ
@given(data=flips(b'\x00\x01\x00\x00' + bytes(range(200))))
def test_the_raw_decoder_refuses_any_damaged_bytes_with_a_codec_error(data):
    from rclpy.serialization import serialize_message

    from anc_bringup import codec
    good = serialize_message(codec.to_msg(np.ones((2, 8)), 64, 2000, 'error@x'))
    for raw in (data, good[:len(data) % len(good)], good[:20] + data[:40] + good[60:]):
        try:
            b, a = codec.decode_cdr(raw, 2, 8, 2000, 'error')
        except codec.CodecError as exc:
            assert str(exc).startswith('error: ')
            continue
        assert a.shape == (2, 8) and np.all(np.isfinite(a)) and b >= 0


def test_codec_stamps_are_the_first_sample_time_in_canonical_form():
    """header.stamp is the time of the frame's first sample: a builtin_interfaces Time with
    0 <= nanosec < 1e9 and sec + nanosec / 1e9 = sample / fs (to the nanosecond, below),
    for sample indices of any second of a long session; it reads back to the index."""
    from anc_bringup import codec
    for fs in (2000, 44100, 48000):
        for sec in (0, 1, 2, 59, 3600, 86_400, 10 ** 7):
            for k in (0, 1, fs // 2, fs - 1):
                i = sec * fs + k
                t = codec.stamp_of(i, fs)
                assert 0 <= t.nanosec < 10 ** 9
                assert t.sec * 10 ** 9 + t.nanosec == i * 10 ** 9 // fs, (fs, i)
                assert t.sec == sec
                assert codec.sample_index(t, fs) == i


def test_codec_refuses_an_empty_or_wrong_shaped_frame_whatever_is_asked():
    """A frame of zero channels or zero samples is refused as empty even when the reader
    does not ask for a shape; a frame of another channel count is refused when it does."""
    from sensor_msgs.msg import Image

    from anc_bringup import codec
    for h, w in ((0, 32), (2, 0), (0, 0)):
        msg = Image(encoding='32FC1', height=h, width=w, step=4 * w, data=b'')
        for channels, samples in ((None, None), (2, None), (None, 32)):
            with pytest.raises(codec.CodecError, match='^f: empty frame'):
                codec.from_msg(msg, channels, samples, 'f')
    three = codec.to_msg(np.ones((3, 32)), 0, 2000)
    with pytest.raises(codec.CodecError, match='^f: 3 channels, expected 2$'):
        codec.from_msg(three, 2, 32, 'f')
    assert codec.from_msg(three, None, 32, 'f').shape == (3, 32)


@settings(max_examples=int(os.environ.get('ANC_FUZZ_EXAMPLES', '100')), deadline=None)
@given(N=st.sampled_from([1, 16, 32, 64]), fs=st.sampled_from([2000, 48000]),
       b=st.integers(0, 10 ** 7), off=st.integers(0, 63))
def test_decode_frame_places_a_frame_by_its_stamp_or_refuses_one_off_the_boundaries(
        N, fs, b, off):
    """The nodes' one decoder: a frame stamped at its first sample b * N is frame b; a
    stamp between frame boundaries is refused, naming the sample."""
    from anc_bringup import codec
    x = np.arange(2 * N, dtype=float).reshape(2, N)
    first = b * N + off % N
    msg = codec.to_msg(x, first, fs)
    if first % N:
        with pytest.raises(codec.CodecError, match=f'^drive: stamp at sample {first} is not '
                                                   f'on a frame boundary$'):
            codec.decode_frame(msg, 2, N, fs, 'drive')
    else:
        got, a = codec.decode_frame(msg, 2, N, fs, 'drive')
        assert got == b
        np.testing.assert_array_equal(a, x)


# -- SessionConfig -------------------------------------------------------------------------
def _good_session() -> dict:
    return SessionConfig(fs=2000, K=2, R=1, N=32, paths='room', paths_name='room',
                         paths_sha256='ab' * 32, reference_rms=(1.0,)).to_dict()


JSONVAL = st.recursive(st.none() | st.booleans() | st.integers(-10 ** 6, 10 ** 6)
                       | st.floats(allow_nan=True) | st.text(max_size=8),
                       lambda c: st.lists(c, max_size=3)
                       | st.dictionaries(st.text(max_size=5), c, max_size=3), max_leaves=6)


@FUZZ
@given(edits=st.dictionaries(st.sampled_from(sorted(_good_session())), JSONVAL, max_size=4),
       drop=st.lists(st.sampled_from(sorted(_good_session())), max_size=2))
def test_session_config_parses_or_refuses(edits, drop):
    d = {**_good_session(), **edits}
    for k in drop:
        d.pop(k, None)
    try:
        cfg = SessionConfig.from_json(json.dumps(d))
    except SessionError as exc:
        assert str(exc)
        return
    except ValueError as exc:  # json.dumps of NaN is JSON-invalid text only for strict
        pytest.fail(f'not a SessionError: {exc!r}')
    assert SessionConfig.from_json(cfg.to_json()) == cfg
    assert cfg.fs >= 1 and cfg.N >= 1 and np.isfinite(cfg.seconds)


@FUZZ
@given(text=st.text(max_size=80))
def test_session_config_from_any_text(text):
    try:
        SessionConfig.from_json(text)
    except SessionError:
        pass


# -- path sets -----------------------------------------------------------------------------
@pytest.fixture(scope='module')
def npz_bytes(tmp_path_factory):
    ps = pathsets.builtin('freefield')
    f = tmp_path_factory.mktemp('ps') / 'ff.npz'
    ps.save(f)
    return f.read_bytes()


@FUZZ
@given(data=st.data())
def test_path_set_loads_or_refuses(npz_bytes, tmp_path_factory, data):
    blob = data.draw(flips(npz_bytes))
    f = tmp_path_factory.mktemp('fz') / 'x.npz'
    f.write_bytes(blob)
    try:
        ps = paths.load(f)
    except paths.PathSetError as exc:
        assert str(exc)
        return
    assert np.all(np.isfinite(ps.primary)) and np.all(np.isfinite(ps.secondary))
    assert ps.fs > 0 and ps.K >= 1


# -- checkpoints ---------------------------------------------------------------------------
@pytest.fixture(scope='module')
def ckpt(tmp_path_factory):
    from anc_core.decnet import train
    ps = pathsets.builtin('freefield')
    cfg = train.default_config(ps, D=8, H=8)
    model, info = train.train(ps, cfg, train.TrainConfig(epochs=1, steps_per_epoch=1,
                                                         batch=2, T=64), progress=False)
    d = train.save(model, info, ps, tmp_path_factory.mktemp('ck') / 'm')
    return ps, d


@FUZZ
@given(data=st.data(), which=st.sampled_from(['decnet.safetensors', 'decnet.json']))
def test_checkpoint_loads_or_refuses(ckpt, tmp_path_factory, data, which):
    from anc_core.decnet import checkpoint
    ps, d = ckpt
    bad = tmp_path_factory.mktemp('fzck') / 'm'
    shutil.copytree(d, bad)
    (bad / which).write_bytes(data.draw(flips((d / which).read_bytes())))
    good = checkpoint.load(d, ps)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            net = checkpoint.load(bad, ps)
    except checkpoint.CheckpointError as exc:
        assert str(exc)
        return
    # accepted: then it computes what the intact one computes (a JSON edit that kept the
    # meaning, such as whitespace or the loss curve)
    y = np.random.default_rng(0).standard_normal((ps.K, 64))
    np.testing.assert_array_equal(net(y), good(y))


# -- WAV -----------------------------------------------------------------------------------
@pytest.fixture(scope='module')
def wav_bytes():
    from scipy.io import wavfile
    buf = io.BytesIO()
    wavfile.write(buf, 4000, (8000 * np.sin(np.arange(800) / 5.0)).astype(np.int16))
    return buf.getvalue()


@FUZZ
@given(data=st.data())
def test_wav_reference_or_refuses(wav_bytes, tmp_path_factory, data):
    f = tmp_path_factory.mktemp('wav') / 'x.wav'
    f.write_bytes(data.draw(flips(wav_bytes)))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            x = noise.make(f'wav:{f}', 2000, 2000, np.random.default_rng(0))
    except noise.NoiseError as exc:
        assert str(exc)
        return
    assert x.shape == (1, 2000) and np.all(np.isfinite(x))
    assert abs(float(x.std()) - 1.0) < 1e-6


# -- CLI arguments -------------------------------------------------------------------------
WORDS = ['run', 'compare', 'train', 'decnet', 'sweep', 'paths', 'show', 'experiment',
         'fig5', '--algorithm', 'c_fxlms', 'nope', '--mu', '--L', '--seconds',
         '--frame-size', '--tau', '--leakage', '--adapt-band', '--seed', '--eta-db',
         '--D', '--H', '--out', '--paths', '0', '-1', '1e9', 'nan', 'inf', '1e-300', '4097',
         '99999999999', 'x', '--normalized', 'auto', '300-100']


@FUZZ
@given(argv=st.lists(st.sampled_from(WORDS), min_size=1, max_size=8))
def test_cli_arguments_parse_or_refuse(argv):
    """The argument layer: argparse refuses (exit 2) with a message, or the controller
    configuration builds or raises its own error; nothing else."""
    from anc_core import cli
    from anc_core.controllers import ControllerError
    p = cli.build_parser()
    try:
        a = p.parse_args(argv)
    except SystemExit as exc:
        assert exc.code == 2 or exc.code == 0
        return
    if hasattr(a, 'mu') and hasattr(a, 'L'):
        try:
            cli._config(a)
        except ControllerError as exc:
            assert str(exc)
