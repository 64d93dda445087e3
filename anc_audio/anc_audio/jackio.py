"""JACK servers, clients and ports for the audio node and the virtual cabin.

A server is named (``jackd -n NAME``): a session's clients find it by that name, so a test
or a launch runs beside any other server on the machine. ``start_dummy`` starts one on the
dummy backend (no sound card, the clock of the period), without realtime scheduling.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time

import numpy as np

INSTALL_HINT = "install Debian's jackd2 (apt-get install jackd2)"


class JackError(RuntimeError):
    pass


def _jack():
    try:
        import jack
    except OSError as exc:  # the library libjack.so.0 is missing
        raise JackError(f'the JACK library is not installed ({exc}): {INSTALL_HINT}') \
            from None
    return jack


def jackd() -> str:
    path = shutil.which('jackd')
    if path is None:
        raise JackError(f'jackd is not on PATH: {INSTALL_HINT}')
    return path


def running(server: str) -> bool:
    """Whether a JACK server of that name answers."""
    jack = _jack()
    try:
        c = jack.Client(f'anc-probe-{os.getpid()}', servername=server or None,
                        no_start_server=True)
    except jack.JackOpenError:
        return False
    c.close()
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


def client(name: str, server: str = ''):
    """A client of the named server (never starting one)."""
    jack = _jack()
    try:
        return jack.Client(name, servername=server or None, no_start_server=True)
    except jack.JackOpenError:
        raise JackError(f'no JACK server {server or "(default)"!r} to connect {name!r} to: '
                        f'start one (jackd, or `anc launch --io jack --jack-server dummy`)') \
            from None


def connect(c, pairs: list[tuple[str, str]]):
    """Connect (source, destination) port names; JackError naming a port that is not
    there, with the ports the server has."""
    jack = _jack()
    have = {p.name for p in c.get_ports(is_audio=True)}
    for src, dst in pairs:
        for name in (src, dst):
            if name not in have:
                raise JackError(f'no JACK port {name!r}; the server has '
                                f'{", ".join(sorted(have)) or "none"}')
        try:
            c.connect(src, dst)
        except jack.JackErrorCode as exc:
            if 'already' not in str(exc):  # a connection that exists is what was asked
                raise JackError(f'cannot connect {src} -> {dst}: {exc}') from None


def read(ports, n: int) -> np.ndarray:
    """The ports' buffers of this cycle as one (len(ports), n) array."""
    out = np.empty((len(ports), n))
    for i, p in enumerate(ports):
        out[i] = p.get_array()
    return out


def write(ports, block: np.ndarray):
    for i, p in enumerate(ports):
        p.get_array()[:] = block[i]
