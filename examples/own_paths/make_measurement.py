"""Write a synthetic "measurement" of a small cabin as WAV files, the way a measurement
system would deliver one: one file per source (the noise source and each control
speaker), one channel per microphone, at 8 kHz, with a system latency in front of every
response.

    python examples/own_paths/make_measurement.py --out measured/

writes measured/engine.wav, measured/speaker1.wav, measured/speaker2.wav and
measured/engine_moved.wav (the noise source moved: a second primary-path measurement, for
Fig. 6), each with 3 channels: the two headrest error microphones and one extra microphone
on the roof. The
paths come from pyroomacoustics' image-source model of a 1.9 x 1.4 x 1.2 m cabin (RT60
0.12 s); its 40-sample fractional-delay offset is kept on purpose, as the latency of the
measurement chain that `anc paths import --trim-common-delay` removes.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
import pyroomacoustics as pra
import soundfile as sf
from scipy import signal

FS = 8000
CABIN = (1.9, 1.4, 1.2)
MICS = [(1.45, 0.50, 0.95), (1.45, 0.90, 0.95), (1.00, 0.70, 1.15)]  # 2 headrests, roof
SPEAKERS = [(1.55, 0.50, 0.95), (1.55, 0.90, 0.95)]  # 10 cm behind each headrest mic
ENGINE = (0.10, 0.30, 0.30)  # noise source low at the front
ENGINE_MOVED = (0.15, 1.10, 0.45)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--out', required=True, help='directory for the WAV files')
    ap.add_argument('--length', type=int, default=2048, help='taps per response at 8 kHz')
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)

    e_abs, max_order = pra.inverse_sabine(0.12, CABIN)
    hpf = pra.constants.get('rir_hpf_enable')
    pra.constants.set('rir_hpf_enable', False)  # no zero-phase filter: a causal one below
    try:
        room = pra.ShoeBox(CABIN, fs=FS, materials=pra.Material(e_abs), max_order=max_order,
                           air_absorption=False)
        for src in [ENGINE] + SPEAKERS + [ENGINE_MOVED]:
            room.add_source(src)
        room.add_microphone_array(np.array(MICS).T)
        room.compute_rir()
    finally:
        pra.constants.set('rir_hpf_enable', hpf)
    sos = signal.butter(2, 60.0, btype='highpass', fs=FS, output='sos')  # transducers
    for s, name in enumerate(['engine', 'speaker1', 'speaker2', 'engine_moved']):
        h = np.zeros((a.length, len(MICS)))
        for m in range(len(MICS)):
            r = signal.sosfilt(sos, room.rir[m][s])[:a.length]
            h[:len(r), m] = r
        h *= 0.05  # the level a measurement system reports, far from 1
        sf.write(out / f'{name}.wav', h.astype(np.float32), FS, subtype='FLOAT')
        print(f'wrote {out / (name + ".wav")}: {a.length} taps x {len(MICS)} mics at {FS} Hz')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
