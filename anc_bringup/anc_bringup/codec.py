"""Audio frames on the wire: ``sensor_msgs/msg/Image``, encoding 32FC1, height = channels,
width = samples, step = 4 * width, little-endian, row c = channel c; header.stamp = time of
the frame's first sample on the simulation clock (sample index = round(stamp * fs))."""

from __future__ import annotations

import array
import struct

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import Image

ENCODING = '32FC1'


class CodecError(ValueError):
    """A malformed frame: wrong encoding, shape, size, byte order, or NaN/Inf."""


def stamp_of(sample_index: int, fs: int) -> Time:
    ns = (int(sample_index) * 1_000_000_000) // int(fs)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def sample_index(stamp: Time, fs: int) -> int:
    return int(round((stamp.sec + stamp.nanosec * 1e-9) * fs))


def to_msg(frame: np.ndarray, first_sample: int, fs: int, frame_id: str = '') -> Image:
    a = np.ascontiguousarray(frame, dtype='<f4')
    if a.ndim != 2:
        raise CodecError(f'frame must be 2-D (channels, samples), got shape {a.shape}')
    msg = Image()
    msg.header.stamp = stamp_of(first_sample, fs)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(a.shape[0]), int(a.shape[1])
    msg.encoding = ENCODING
    msg.is_bigendian = 0
    msg.step = 4 * msg.width
    msg.data = array.array('B', a.tobytes())
    return msg


def from_msg(msg: Image, channels: int | None = None, samples: int | None = None,
             what: str = 'frame') -> np.ndarray:
    """Image -> float64 (channels, samples), or CodecError naming what is wrong."""
    if msg.encoding != ENCODING:
        raise CodecError(f'{what}: encoding {msg.encoding!r}, expected {ENCODING!r}')
    if msg.is_bigendian:
        raise CodecError(f'{what}: big-endian data, expected little-endian')
    h, w = int(msg.height), int(msg.width)
    if h < 1 or w < 1:
        raise CodecError(f'{what}: empty frame ({h} x {w})')
    if msg.step != 4 * w:
        raise CodecError(f'{what}: step {msg.step}, expected {4 * w} for width {w}')
    if len(msg.data) != 4 * h * w:
        raise CodecError(f'{what}: {len(msg.data)} data bytes, expected {4 * h * w} '
                         f'for {h} x {w}')
    if channels is not None and h != channels:
        raise CodecError(f'{what}: {h} channels, expected {channels}')
    if samples is not None and w != samples:
        raise CodecError(f'{what}: {w} samples, expected {samples}')
    return _finite(np.frombuffer(msg.data, dtype='<f4').reshape(h, w), what)


def _finite(a: np.ndarray, what: str) -> np.ndarray:
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise CodecError(f'{what}: contains NaN or Inf')
    return a


def _frame_index(idx: int, samples: int, what: str) -> int:
    if idx % samples:
        raise CodecError(f'{what}: stamp at sample {idx} is not on a frame boundary')
    return idx // samples



def decode_frame(msg: Image, channels: int, samples: int, fs: int,
                 what: str = 'frame') -> tuple[int, np.ndarray]:
    """A frame off the wire: (frame index, float64 (channels, samples)), or CodecError
    naming what is wrong (``from_msg``'s checks, and a stamp off the frame boundaries)."""
    a = from_msg(msg, channels, samples, what)
    return _frame_index(sample_index(msg.header.stamp, fs), samples, what), a

def decode_cdr(data: bytes, channels: int, samples: int, fs: int, what: str = 'frame',
               frames: bool = False) -> tuple[int, np.ndarray]:
    """``decode_frame`` of a serialized Image (a raw subscription's bytes, CDR
    little-endian), without building the message: the same checks, CodecError naming what
    is wrong (also a truncated or foreign payload). ``frames``: a block of whole frames of
    ``samples`` (its width any positive multiple of it)."""
    try:
        if len(data) < 8 or data[1] != 1:
            raise CodecError(f'{what}: not a little-endian CDR message')
        body = memoryview(data)[4:]

        def string(o):
            (n,) = struct.unpack_from('<I', body, o)
            if o + 4 + n > len(body):
                raise CodecError(f'{what}: truncated message')
            return bytes(body[o + 4:o + 4 + n]).rstrip(b'\0').decode(), o + 4 + n

        sec, nsec = struct.unpack_from('<iI', body, 0)
        _frame_id, o = string(8)
        o = (o + 3) & ~3
        h, w = struct.unpack_from('<II', body, o)
        enc, o = string(o + 8)
        big = body[o]
        o = (o + 1 + 3) & ~3
        step, n = struct.unpack_from('<II', body, o)
    except (struct.error, IndexError, UnicodeDecodeError):
        raise CodecError(f'{what}: truncated or not a sensor_msgs/Image') from None
    if enc != ENCODING:
        raise CodecError(f'{what}: encoding {enc!r}, expected {ENCODING!r}')
    if big:
        raise CodecError(f'{what}: big-endian data, expected little-endian')
    if h != channels or (w % samples if frames else w != samples) or w < 1:
        raise CodecError(f'{what}: {h} x {w} frame, expected {channels} x '
                         + (f'a multiple of {samples}' if frames else f'{samples}'))
    if step != 4 * w or n != 4 * h * w or o + 8 + n > len(body):
        raise CodecError(f'{what}: step {step} and {n} data bytes, expected {4 * w} and '
                         f'{4 * h * w}')
    a = _finite(np.frombuffer(body, dtype='<f4', count=h * w, offset=o + 8).reshape(h, w),
                what)
    return _frame_index(int(round((sec + nsec * 1e-9) * fs)), samples, what), a


def float_array(values) -> array.array:
    """Fast payload for Float32MultiArray.data (the per-element checks are slow)."""
    return array.array('f', np.ascontiguousarray(values, dtype=np.float32).tobytes())
