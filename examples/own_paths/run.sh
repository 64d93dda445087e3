#!/usr/bin/env bash
# Bring your own paths, end to end: a synthetic measurement as WAV files -> a path set ->
# every controller on it. Run from the repository root after `make venv`:
#     examples/own_paths/run.sh [WORKDIR]
set -euo pipefail
W=${1:-results/own_paths}
ANC=.venv/bin/anc
export AMENT_PREFIX_PATH=${AMENT_PREFIX_PATH:-$PWD/.venv}
mkdir -p "$W"
# 1. the measurement: engine.wav, speaker1.wav, speaker2.wav, engine_moved.wav (3 mics
#    each, 8 kHz)
.venv/bin/python examples/own_paths/make_measurement.py --out "$W/measured"
# 2. import: mics 0 and 1 are the error mics, resampled to 2 kHz, the common latency removed
rm -f "$W/cabin.npz"
$ANC paths import --out "$W/cabin.npz" --fs 2000 --Lp 128 --Ls 32 \
    --primary "$W/measured/engine.wav" \
    --secondary "$W/measured/speaker1.wav" "$W/measured/speaker2.wav" \
    --mics 0,1 --trim-common-delay --name cabin --licence CC0-1.0 \
    --source "examples/own_paths/make_measurement.py (synthetic)"
# the same speakers with the noise source moved (for `anc experiment fig6 --switch-to`)
rm -f "$W/cabin-moved.npz"
$ANC paths import --out "$W/cabin-moved.npz" --fs 2000 --Lp 128 --Ls 32 \
    --primary "$W/measured/engine_moved.wav" \
    --secondary "$W/measured/speaker1.wav" "$W/measured/speaker2.wav" \
    --mics 0,1 --trim-common-delay --name cabin-moved --licence CC0-1.0
# 3. what the set is: delays, energies, causality margin, stability margin (and a plot)
$ANC paths show "$W/cabin.npz" --png "$W/cabin.png"
# 4. every controller at its defaults (DecNet and Deep MANC are trained on first use)
$ANC compare --paths "$W/cabin.npz" --noise white --seconds 30 --out "$W/compare"
# 5. the figures on it (full size: minutes; add --quick for a smoke run)
# $ANC experiment fig4 --paths "$W/cabin.npz" --channel 2 --out "$W/fig4"
# $ANC experiment fig5 --paths "$W/cabin.npz" --out "$W/fig5"
# $ANC experiment fig6 --paths "$W/cabin.npz" --switch-to "$W/cabin-moved.npz" --out "$W/fig6"
