"""JACK servers, clients and ports for the audio node and the JACK plant.

A server is named (``jackd -n NAME``): a session's clients find it by that name, so a test
or a launch runs beside any other server on the machine. ``start_dummy`` starts one on the
dummy backend (no sound card, the clock of the period), without realtime scheduling.

:class:`Ring` is the realtime side of both clients: a small C client (``jackring.c``,
compiled on first use against libjack) whose process cycle only copies the ports' blocks
into and out of lock-free rings. Python runs beside it, on a thread of its own: no
interpreter, no GIL and no garbage collector in JACK's thread.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import pathlib
import shutil
import signal
import subprocess
import tempfile
import threading
import time

import numpy as np

INSTALL_HINT = "install Debian's jackd2 (apt-get install jackd2)"
DEV_HINT = "install Debian's libjack-jackd2-dev and gcc (apt-get install libjack-jackd2-dev gcc)"
SOURCE = pathlib.Path(__file__).with_name('jackring.c')
STATS = ('cycles', 'xruns', 'dropped', 'late', 'period_changes', 'cycle_ns_max',
         'cycle_ns_sum', 'shutdown')


class JackError(RuntimeError):
    pass


def jackd() -> str:
    path = shutil.which('jackd')
    if path is None:
        raise JackError(f'jackd is not on PATH: {INSTALL_HINT}')
    return path


def running(server: str) -> bool:
    """Whether a JACK server of that name answers."""
    lib = library()
    lib.jr_quiet(1)
    try:
        Ring(f'anc-probe-{os.getpid()}', server, [], []).close()
    except JackError as exc:
        if 'no JACK server' in str(exc):
            return False
        raise
    finally:
        lib.jr_quiet(0)
    return True


def start_dummy(server: str, rate: int = 48000, period: int = 192,
                timeout_s: float = 10.0) -> subprocess.Popen:
    """``jackd --no-realtime -n SERVER -d dummy -r RATE -p PERIOD``, once it answers; the
    caller stops it (:func:`stop`). JackError naming its output if it does not start."""
    if not 16 <= period <= 8192 or not 8000 <= rate <= 192000:
        raise JackError(f'period must be 16 .. 8192 samples and rate 8000 .. 192000 Hz, got '
                        f'{period} and {rate}')
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen([jackd(), '--no-realtime', '-n', server, '-d', 'dummy',
                             '-r', str(int(rate)), '-p', str(int(period))],
                            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            break
        if running(server):
            return proc
        time.sleep(0.1)
    stop(proc)
    log.seek(0)
    raise JackError(f'jackd (dummy, {rate} Hz, period {period}) did not start: '
                    + log.read().decode(errors='replace')[-600:].strip())


def stop(proc: subprocess.Popen | None, timeout_s: float = 5.0):
    from anc_bringup.launcher import stop as end

    end(proc, timeout_s, signal.SIGTERM)


_LIB = None
_LIB_LOCK = threading.Lock()


def library() -> ctypes.CDLL:
    """The compiled ring client, built once per source (kept in the cache directory,
    keyed by the source's hash); JackError naming what to install when it cannot be."""
    global _LIB
    with _LIB_LOCK:
        if _LIB is not None:
            return _LIB
        from anc_core.cache import cache_dir

        src = SOURCE.read_bytes()
        so = cache_dir() / 'native' / f'jackring-{hashlib.sha256(src).hexdigest()[:12]}.so'
        if not so.is_file():
            cc = shutil.which(os.environ.get('CC', 'gcc'))
            if cc is None:
                raise JackError(f'no C compiler to build the JACK ring client: {DEV_HINT}')
            so.parent.mkdir(parents=True, exist_ok=True)
            tmp = so.with_suffix(f'.{os.getpid()}.tmp')
            p = subprocess.run([cc, '-O2', '-shared', '-fPIC', '-o', str(tmp), str(SOURCE),
                                '-ljack', '-lpthread'], capture_output=True, text=True)
            if p.returncode:
                tmp.unlink(missing_ok=True)
                raise JackError(f'cannot build the JACK ring client ({p.stderr.strip()[-300:]}'
                                f'): {DEV_HINT}')
            os.replace(tmp, so)
        try:
            lib = ctypes.CDLL(str(so))
        except OSError as exc:  # the library libjack.so.0 is missing
            raise JackError(f'the JACK library is not installed ({exc}): {INSTALL_HINT}') \
                from None
        vp, cp, i, i64p = ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, \
            ctypes.POINTER(ctypes.c_int64)
        fp = ctypes.POINTER(ctypes.c_float)
        for name, res, args in (
                ('jr_open', vp, [cp, cp, i, cp, i, cp, i, cp, i]),
                ('jr_ok', i, [vp]), ('jr_activate', i, [vp]), ('jr_rate', i, [vp]),
                ('jr_period', i, [vp]), ('jr_cpu_load', ctypes.c_float, [vp]),
                ('jr_port_name', cp, [vp, i, i]), ('jr_connect', i, [vp, cp, cp]),
                ('jr_ports', i, [vp, cp, i]), ('jr_read', i, [vp, fp, i64p, i]),
                ('jr_write', i, [vp, ctypes.c_int64, fp]), ('jr_stats', None, [vp, i64p]),
                ('jr_close', None, [vp]), ('jr_quiet', None, [i])):
            f = getattr(lib, name)
            f.restype, f.argtypes = res, args
        _LIB = lib
        return lib


class Ring:
    """A JACK client of the named server with ``inputs`` and ``outputs`` ports (short
    names), whose process cycle moves blocks only (see ``jackring.c``):

    - :meth:`read` gives the capture blocks (len(inputs), P) in order with their cycle
      numbers (a gap: cycles whose block was dropped while the reader was a ring behind);
    - :meth:`write` puts a playback block (len(outputs), P) on cycle c's slot, played in
      cycle c if it is there in time; silence otherwise (``late``).

    A block read from cycle c can be answered for cycle c + 1 at the earliest: one period
    more than a process callback that computes in the cycle."""

    def __init__(self, name: str, server: str, inputs: list[str], outputs: list[str],
                 slots: int = 64):
        lib = self.lib = library()
        err = ctypes.create_string_buffer(512)
        h = lib.jr_open(name.encode(), (server or '').encode(), len(inputs),
                        '\n'.join(inputs).encode(), len(outputs),
                        '\n'.join(outputs).encode(), int(slots), err, len(err))
        if not h or not lib.jr_ok(h):
            if h:
                lib.jr_close(h)
            if 'no server' in err.value.decode():
                raise JackError(f'no JACK server {server or "(default)"!r} to connect '
                                f'{name!r} to: start one (jackd, or `anc launch --io jack '
                                f'--jack-server dummy`)')
            raise JackError(f'JACK client {name!r}: {err.value.decode()}')
        self.h, self.slots = h, int(slots)
        self.n_in, self.n_out = len(inputs), len(outputs)
        self.samplerate, self.blocksize = lib.jr_rate(h), lib.jr_period(h)
        self.name = name
        self._buf = np.zeros((self.n_in, self.blocksize), dtype=np.float32)
        self._fp = ctypes.POINTER(ctypes.c_float)
        self._cycle = ctypes.c_int64()
        self._closed = False

    def port_names(self, output: bool) -> list[str]:
        n = self.n_out if output else self.n_in
        return [self.lib.jr_port_name(self.h, int(output), i).decode() for i in range(n)]

    def ports(self) -> set[str]:
        need = self.lib.jr_ports(self.h, None, 0)
        buf = ctypes.create_string_buffer(need + 1)
        self.lib.jr_ports(self.h, buf, len(buf))
        return {p for p in buf.value.decode().split('\n') if p}

    def connect_ports(self, capture_from: list, playback_to: list, R: int, K: int):
        """Connect ``capture_from`` (R references, then K mics) to the capture ports and
        the speakers to ``playback_to``, in order ('' or an empty list: left as they are);
        ValueError for a list of the wrong length."""
        src, dst = [s for s in capture_from if s], [s for s in playback_to if s]
        cap, play = self.port_names(False), self.port_names(True)
        if src and len(src) != len(cap):
            raise ValueError(f"capture_from names {len(src)} ports; the node has "
                             f"{len(cap)} (R {R} references, then K {K} mics)")
        if dst and len(dst) != len(play):
            raise ValueError(f"playback_to names {len(dst)} ports; the node has "
                             f"{len(play)} speakers")
        self.connect([(s, p) for s, p in zip(src, cap, strict=False)]
                     + [(p, d) for p, d in zip(play, dst, strict=False)])

    def connect(self, pairs: list[tuple[str, str]]):
        """Connect (source, destination) port names; JackError naming a port that is not
        there, with the ports the server has."""
        have = self.ports()
        for src, dst in pairs:
            for name in (src, dst):
                if name not in have:
                    raise JackError(f'no JACK port {name!r}; the server has '
                                    f'{", ".join(sorted(have)) or "none"}')
            r = self.lib.jr_connect(self.h, src.encode(), dst.encode())
            if r:
                raise JackError(f'cannot connect {src} -> {dst}: JACK error {r}')

    def activate(self):
        if self.lib.jr_activate(self.h):
            raise JackError(f'cannot activate JACK client {self.name!r}')

    def read(self, timeout_s: float = 0.1) -> tuple[int, np.ndarray] | None:
        """(cycle, capture block as float64) or None after ``timeout_s`` without one;
        JackError once the server has shut the client down."""
        r = self.lib.jr_read(self.h, self._buf.ctypes.data_as(self._fp),
                             ctypes.byref(self._cycle), int(timeout_s * 1000))
        if r < 0:
            raise JackError('the JACK server shut the client down')
        if r == 0:
            return None
        return self._cycle.value, self._buf.astype(np.float64)

    def write(self, cycle: int, block: np.ndarray) -> int:
        """0: on time; 1: cycle ``cycle`` has run (the block is dropped); 2: more than a
        ring ahead."""
        b = np.ascontiguousarray(block, dtype=np.float32)
        if b.shape != (self.n_out, self.blocksize):
            raise ValueError(f'a playback block of shape {b.shape}; expected '
                             f'({self.n_out}, {self.blocksize})')
        return self.lib.jr_write(self.h, int(cycle), b.ctypes.data_as(self._fp))

    def stats(self) -> dict:
        out = (ctypes.c_int64 * len(STATS))()
        self.lib.jr_stats(self.h, out)
        return dict(zip(STATS, (int(v) for v in out), strict=True))

    def cpu_load(self) -> float:
        return float(self.lib.jr_cpu_load(self.h))

    def close(self):
        if not self._closed:
            self._closed = True
            self.lib.jr_close(self.h)


def serve_node(ring: Ring, cycle, done: threading.Event, ahead: int, errors: list,
               a: dict, name: str) -> threading.Thread:
    """An audio node's ring served (:func:`start`; an error of the cycle goes into
    ``errors`` and the node ends with it, in silence) and its ports connected as the
    node's parameters ``a`` say (``capture_from``, ``playback_to``; ValueError, JackError)."""
    import gc

    def failed(exc):
        errors.append(f'process cycle: {exc!r}')

    gc.freeze()  # start-up objects leave the collector's work: shorter pauses
    t = start(ring, cycle, done, ahead, failed, name)
    ring.connect_ports(a['capture_from'], a['playback_to'], a['R'], a['K'])
    return t


def ports(R: int, K: int) -> tuple[list[str], list[str]]:
    """An audio node's ports: (capture ref_1..ref_R, err_1..err_K; playback spk_1..spk_K)."""
    return [f'ref_{r + 1}' for r in range(R)] + [f'err_{k + 1}' for k in range(K)], \
        [f'spk_{k + 1}' for k in range(K)]


def start(ring: Ring, cycle, done: threading.Event, ahead: int = 1, on_error=None,
          name: str = 'anc-ring') -> threading.Thread:
    """Activate ``ring`` and :func:`serve` it from a daemon thread, returned running."""
    t = threading.Thread(target=serve, args=(ring, cycle, done, ahead, on_error), name=name,
                         daemon=True)
    ring.activate()
    t.start()
    return t


def faults(stats: dict) -> list[str]:
    """What in a ring's counts (:meth:`Ring.stats`) ends a node: a period change, a
    shutdown by the server."""
    return (['the server changed its period'] if stats['period_changes'] else []) + \
        (['the JACK server shut the client down'] if stats['shutdown'] else [])


def serve(ring: Ring, cycle, done: threading.Event, ahead: int = 1,
          on_error=None) -> dict:
    """The Python side of a :class:`Ring` until ``done``: each capture block, in order,
    through ``cycle(block) -> playback block``, written ``ahead`` cycles after the cycle
    that captured it. A gap (blocks the cycle dropped) is filled with silence so that the
    stream stays whole and on time. Returns counts: blocks, dropped, late writes."""
    counts = {'blocks': 0, 'dropped': 0, 'late_writes': 0}
    last = None
    silence = np.zeros((ring.n_in, ring.blocksize))
    while not done.is_set():
        try:
            got = ring.read(0.1)
        except JackError as exc:
            if on_error is None:
                raise
            on_error(exc)
            return counts
        if got is None:
            continue
        c, cap = got
        blocks = [(c, cap)]
        if last is not None and c > last + 1:
            counts['dropped'] += c - last - 1
            blocks = [(j, silence) for j in range(last + 1, c)] + blocks
        last = c
        for j, blk in blocks:
            try:
                out = cycle(blk)
            except Exception as exc:  # noqa: BLE001  (the caller decides; silence plays)
                if on_error is None:
                    raise
                on_error(exc)
                return counts
            counts['blocks'] += 1
            if ring.write(j + ahead, out) == 1:
                counts['late_writes'] += 1
    return counts
