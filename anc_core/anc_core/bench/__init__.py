"""``make bench``: speed of the controllers at the paper's setup, measured side by side.

Paper's setup: K = 2, Lp 128, Ls 32, L 160, fs 2000 Hz, 60 s of white noise on the
built-in room. Prints realtime factors (simulated s per wall s, median of runs) and the
ratio to a straightforward per-sample numpy CFxLMS loop timed in the same run, and checks
that the results are identical to it (max abs difference below 1e-9). Then DecNet-LMS and
inverse FxLMS at frame sizes 1 and 32, DecNet training time, and DecNet-LMS's arithmetic
rate (MACs/sample x 2 x fs x realtime factor) against a large float32 matmul timed in the
same run. Last, DecNet-LMS at frame 1 beside a plain numpy per-sample loop of its network
alone (``reference.decnet_numpy``), alternated, over 4 s of white noise on the room.
The nonlinear loudspeaker's cost to the plant and the nonlinear baselines against their
numpy loops (:mod:`anc_core.bench.nonlinear`). Then every controller's cost against
K = 2, 4, 8 (:mod:`anc_core.bench.scale`).
"""

from __future__ import annotations

import os

# Like the controller node: one BLAS thread for the small per-frame products (idle OpenBLAS
# threads spin and distort every other timing on 2 cores). Set before numpy loads.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import argparse  # noqa: E402
import pathlib  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from .. import engine, pathsets, plant, reference  # noqa: E402
from ..controllers import ControllerConfig  # noqa: E402
from ..jsonio import write_json  # noqa: E402

TARGET_RATIO = 50.0
TARGET_RTF = 800.0
TARGET_FRAME1_VS_NUMPY = 2.0  # decnet_lms at frame 1 vs the numpy per-sample DecNet loop


def _median_rtf(fn, seconds: float, repeats: int) -> float:
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
    return seconds / statistics.median(walls)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='anc-bench')
    ap.add_argument('--seconds', type=float, default=60.0)
    ap.add_argument('--repeats', type=int, default=5)
    ap.add_argument('--out', default='results/bench.json')
    ap.add_argument('--no-graph', action='store_true', help='skip the ROS graph part')
    ap.add_argument('--realtime-seconds', type=float, default=60.0)
    ap.add_argument('--frame1-seconds', type=float, default=4.0,
                    help='signal length of the DecNet frame-1 vs numpy comparison')
    ap.add_argument('--bag-only', action='store_true', help='only the recorder benchmark')
    ap.add_argument('--check', action='store_true',
                    help='exit 1 when a target is not met (by default the benchmark '
                         'reports every figure against its target and exits 0)')
    a = ap.parse_args(argv)
    extra = _plugins()
    if a.bag_only:
        if 'bag' not in extra:
            print('anc-bench: the bag benchmark needs anc_bringup installed', file=sys.stderr)
            return 2
        report = {}
        ok = extra['bag'](report)
        write_json(pathlib.Path(a.out), report)
        return _verdict(ok, a.check)

    ps = pathsets.builtin('room')
    n = int(a.seconds * ps.fs)
    sig = plant.make_signals(ps, 'white', n, seed=0)
    cfg = ControllerConfig(L=160, mu=2e-3)
    # Warm-up: compile (or load the cached) kernels outside the timings.
    small = plant.Signals(sig.x[:, :512], sig.d[:, :512], sig.eta[:, :512])
    for alg in ('dc_fxlms', 'c_fxlms'):
        for fs_ in (1, 32):
            engine.run(ps, alg, small, cfg, frame_size=fs_)

    print(f'paper setup: K={ps.K} Lp={ps.Lp} Ls={ps.Ls} L={cfg.L} fs={ps.fs} '
          f'{a.seconds:g} s white noise, median of {a.repeats} runs')
    ref_out = []

    def numpy_loop():
        ref_out[:] = [reference.cfxlms_numpy(ps.primary, ps.secondary, ps.secondary, sig.x,
                                             sig.eta, cfg.L, cfg.mu)[0]]

    numpy_rtf = _median_rtf(numpy_loop, a.seconds, 3)
    e_ref = ref_out[0]
    rows = [{'what': 'numpy per-sample CFxLMS loop', 'frame': 1, 'rtf': numpy_rtf,
             'ratio': 1.0}]
    results = {}
    for alg in ('dc_fxlms', 'c_fxlms'):
        for fs_ in (1, 32):
            rtf = _median_rtf(lambda alg=alg, fs_=fs_: engine.run(ps, alg, sig, cfg,
                                                                  frame_size=fs_),
                              a.seconds, a.repeats)
            rows.append({'what': alg, 'frame': fs_, 'rtf': rtf, 'ratio': rtf / numpy_rtf})
            results[(alg, fs_)] = rtf
    res = engine.run(ps, 'c_fxlms', sig, cfg, frame_size=1)
    maxdiff = float(np.max(np.abs(res.e - e_ref)))

    print(f'{"implementation":<30} {"frame":>5} {"x realtime":>11} {"vs numpy":>9}')
    for r in rows:
        print(f'{r["what"]:<30} {r["frame"]:>5} {r["rtf"]:>11.0f} {r["ratio"]:>8.1f}x')
    ratio = results[('c_fxlms', 1)] / numpy_rtf
    ok_ratio = ratio >= TARGET_RATIO
    ok_rtf = results[('c_fxlms', 1)] >= TARGET_RTF
    ok_same = maxdiff < 1e-9
    print(f'c_fxlms frame 1 vs numpy loop: {ratio:.1f}x (target {TARGET_RATIO:g}x: '
          f'{"met" if ok_ratio else "NOT met"}), {results[("c_fxlms", 1)]:.0f}x real time '
          f'(target {TARGET_RTF:g}x: {"met" if ok_rtf else "NOT met"})')
    print(f'max |e_c_fxlms - e_numpy| = {maxdiff:.2e} (target < 1e-9: '
          f'{"met" if ok_same else "NOT met"})')
    report = {'rows': rows, 'c_fxlms_vs_numpy': ratio, 'max_abs_diff': maxdiff}
    ok_dec = bench_decoupled(ps, sig, a, report)
    ok_dec &= bench_decnet_frame1(ps, a.frame1_seconds, report)
    from . import sweep as bench_sweep
    ok_dec &= bench_sweep.run(report)
    ok_dec &= bench_block_edges(report)
    from . import identify as bench_identify
    ok_dec &= bench_identify.run(report)
    from . import audio as bench_audio
    ok_dec &= bench_audio.run(report)
    from . import nonlinear as bench_nonlinear
    ok_dec &= bench_nonlinear.run(report)
    from . import scale as bench_scale
    ok_dec &= bench_scale.run(report, pathlib.Path(a.out).parent)
    ok_graph = True
    if not a.no_graph:  # the ROS parts, registered by anc_bringup ('anc.bench')
        if 'graph' in extra:
            ok_graph = extra['graph'](report, realtime_seconds=a.realtime_seconds)
        if 'bag' in extra:
            ok_graph &= extra['bag'](report)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, report)
    print(f'-> {out}')
    return _verdict(ok_same and (ok_ratio or ok_rtf) and ok_dec and ok_graph, a.check)


def _verdict(ok: bool, check: bool) -> int:
    """The exit status: a benchmark reports (0), unless asked to check its targets."""
    print('all targets met' if ok else
          'some targets are NOT met (see above)' + ('' if check else
                                                    '; make bench CHECK=1 fails on that'))
    return 1 if check and not ok else 0


TARGET_EDGE_FRACTION = 0.2  # of the frame period: the longest signal draw at a block edge


def bench_block_edges(report, seconds: float = 250.0, pace: float = 20.0) -> bool:
    """The simulator's clock side of a frame (``SignalStream.frame``) over a session that
    crosses two 120-s block edges, paced at ``pace`` x real time as a wall-clock simulator
    would call it: the longest call after frame 0 (which draws the first block at start-up)
    without and with prefetch, side by side."""
    ps = pathsets.builtin('room')
    N = 32
    period = N / ps.fs
    n = int(seconds * ps.fs) // N * N
    worst = {}
    for prefetch in (False, True):
        st = plant.SignalStream(ps, 'car', 0, prefetch=prefetch, total=n)
        times = []
        t_next = time.perf_counter()
        for a in range(0, n, N):
            t0 = time.perf_counter()
            st.frame(a, N)
            times.append(time.perf_counter() - t0)
            t_next += period / pace
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        st.close()
        times = np.array(times[1:])  # frame 0 draws the first block at start-up
        worst[prefetch] = {'max_ms': 1e3 * float(times.max()),
                           'p999_ms': 1e3 * float(np.percentile(times, 99.9))}
    frac = worst[True]['max_ms'] / (1e3 * period)
    print(f'simulator signals over {seconds:g} s (two 120-s block edges, car noise, room, '
          f'frame {N}, paced at {pace:g}x): longest frame draw {worst[False]["max_ms"]:.1f} ms '
          f'without prefetch, {worst[True]["max_ms"]:.2f} ms with it '
          f'({100 * frac:.1f} % of the {1e3 * period:.0f}-ms period; target < '
          f'{100 * TARGET_EDGE_FRACTION:.0f} %: '
          f'{"met" if frac < TARGET_EDGE_FRACTION else "NOT met"})')
    report['block_edges'] = {'without_prefetch': worst[False], 'with_prefetch': worst[True]}
    return frac < TARGET_EDGE_FRACTION


def _plugins() -> dict:
    """Benchmarks of other packages, by name ('anc.bench' entry points)."""
    import importlib.metadata
    return {ep.name: ep.load() for ep in importlib.metadata.entry_points(group='anc.bench')}


def matmul_peak_gflops(n: int = 2048, repeats: int = 5) -> float:
    """float32 n x n matrix product on every core (torch), best of ``repeats``: the
    machine's practical peak."""
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    g = torch.Generator().manual_seed(0)
    a = torch.randn(n, n, generator=g)
    b = torch.randn(n, n, generator=g)
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(repeats))
    return 2 * n ** 3 / best / 1e9


def gemm_ceiling_gflops(net, frame: int = 32, repeats: int = 2000) -> float:
    """The two products of one batched DecNet frame alone (the same shapes and float32
    BLAS calls as ``DecNetInference.__call__``, no tanh, no LMS, no Python around them):
    the most the frame-``frame`` forward could reach on this machine's BLAS."""
    K, D, KH = net.A.shape
    rng = np.random.default_rng(0)
    win = rng.standard_normal((K, frame, D)).astype(np.float32)
    z = np.empty((K, frame, KH), dtype=np.float32)
    for _ in range(50):
        np.matmul(win, net.A, out=z)
        np.matmul(z, net.B)
    t0 = time.perf_counter()
    for _ in range(repeats):
        np.matmul(win, net.A, out=z)
        np.matmul(z, net.B)
    per_frame = (time.perf_counter() - t0) / repeats
    flops = 2 * K * frame * D * KH + 2 * K * frame * KH * net.B.shape[2]
    return flops / per_frame / 1e9


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def bench_decoupled(ps, sig, a, report) -> bool:
    """DecNet-LMS and inverse FxLMS speed, DecNet training time, arithmetic rate."""
    from ..decnet import train

    cfg = ControllerConfig(L=160, mu=1.25e-4)
    small = plant.Signals(sig.x[:, :512], sig.d[:, :512], sig.eta[:, :512])
    rows = []
    for alg in ('inverse_fxlms', 'decnet_lms'):
        for fs_ in (1, 32):
            engine.run(ps, alg, small, cfg, frame_size=fs_)  # warm-up
            rtf = _median_rtf(lambda alg=alg, fs_=fs_: engine.run(ps, alg, sig, cfg,
                                                                  frame_size=fs_),
                              a.seconds, max(1, a.repeats // 2))
            rows.append({'what': alg, 'frame': fs_, 'rtf': rtf})
    # Training and the peak use torch's threads: measured after the controller timings.
    t_train = _timed(lambda: train.train(ps, train.default_config(ps), progress=False))
    peak = matmul_peak_gflops()
    ctrl = engine.make_controller('decnet_lms', ps, cfg)
    macs = ctrl.macs_per_sample()
    ceiling = gemm_ceiling_gflops(ctrl.decoupler)
    rtf = {(r['what'], r['frame']): r['rtf'] for r in rows}
    rate = {f: macs * 2 * ps.fs * rtf[('decnet_lms', f)] / 1e9 for f in (1, 32)}
    print(f'{"implementation":<30} {"frame":>5} {"x realtime":>11}')
    for r in rows:
        print(f'{r["what"]:<30} {r["frame"]:>5} {r["rtf"]:>11.1f}')
    print(f'DecNet training (default config, room, early stop): {t_train:.1f} s')
    print(f'decnet_lms: {macs} MAC/sample -> {rate[1]:.2f} GFLOP/s at frame 1, '
          f'{rate[32]:.2f} GFLOP/s at frame 32; float32 2048^2 matmul peak (torch, '
          f'all cores) {peak:.1f} '
          f'GFLOP/s ({100 * rate[32] / peak:.1f} % at frame 32)')
    print(f'ceiling: the two GEMMs of a 32-sample DecNet frame alone (1 BLAS thread, as in '
          f'the node) run at {ceiling:.1f} GFLOP/s = {100 * ceiling / peak:.1f} % of the '
          f'peak; decnet_lms reaches {100 * rate[32] / ceiling:.0f} % of that ceiling')
    ok1 = rtf[('decnet_lms', 1)] >= 10
    ok32 = rtf[('decnet_lms', 32)] >= 25
    okp = rate[32] >= 0.3 * peak
    print(f'targets: frame 1 >= 10x ({"met" if ok1 else "NOT met"}), frame 32 >= 25x '
          f'({"met" if ok32 else "NOT met"}), >= 30 % of matmul peak '
          f'({"met" if okp else "NOT met"})')
    report.update({'decoupled_rows': rows, 'decnet_train_s': t_train,
                   'decnet_macs_per_sample': macs, 'decnet_gflops': rate,
                   'matmul_peak_gflops': peak, 'frame32_gemm_ceiling_gflops': ceiling})
    return ok1 and ok32


def bench_decnet_frame1(ps, seconds: float, report, repeats: int = 3) -> bool:
    """decnet_lms at frame size 1 (``engine.run``, the fused compiled loop) beside a plain
    numpy loop that evaluates the same network sample by sample (``reference.
    decnet_numpy``: per sample and input channel one (D,) x (D, K*H) and one
    (K*H,) x (K*H, K) float32 product and the tanh), over the same white-noise length,
    alternated, median of ``repeats``. decnet_lms is timed over ``engine.run`` with its
    controller built beforehand (the build, which measures the decoupled plant for the
    adaptation band, is reported apart, and end to end). Target: >= 2x the numpy loop."""
    cfg = ControllerConfig(L=160, mu=1.25e-4)
    n = int(seconds * ps.fs)
    sig = plant.make_signals(ps, 'white', n, seed=0)
    small = plant.Signals(sig.x[:, :512], sig.d[:, :512], sig.eta[:, :512])
    engine.run(ps, 'decnet_lms', small, cfg, frame_size=1)  # warm-up (trains on first use)
    net = engine.make_controller('decnet_lms', ps, cfg).decoupler
    y_w = net.scale * np.random.default_rng(1).standard_normal((net.K, n))
    walls = {'numpy': [], 'decnet_lms': [], 'build': []}
    ref = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        ref = reference.decnet_numpy(net.A, net.c, net.B, net.b_out, net.scale, y_w)
        walls['numpy'].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ctrl = engine.make_controller('decnet_lms', ps, cfg, sig.x)
        walls['build'].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        engine.run(ps, 'decnet_lms', sig, cfg, frame_size=1, controller=ctrl)
        walls['decnet_lms'].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in walls.items()}
    net.reset()  # the per-sample kernel (frames below BATCH_MIN) against the numpy loop
    m = min(n, 2000)
    out = np.hstack([net(y_w[:, i:i + 4]) for i in range(0, m, 4)])
    diff = float(np.max(np.abs(out - ref[:, :m])) / np.max(np.abs(ref[:, :m])))
    rtf_np, rtf = seconds / med['numpy'], seconds / med['decnet_lms']
    rtf_e2e = seconds / (med['decnet_lms'] + med['build'])
    ratio = rtf / rtf_np
    ok = ratio >= TARGET_FRAME1_VS_NUMPY
    print(f'DecNet frame 1, {seconds:g} s white noise on {ps.name}, alternated, median of '
          f'{repeats}:')
    print(f'  numpy per-sample DecNet loop (network only) {rtf_np:8.1f}x real time')
    print(f'  decnet_lms frame 1 (engine.run, fused)      {rtf:8.1f}x real time = '
          f'{ratio:.2f}x the numpy loop (target {TARGET_FRAME1_VS_NUMPY:g}x: '
          f'{"met" if ok else "NOT met"})')
    print(f'  building the controller {med["build"]:.2f} s; end to end with it '
          f'{rtf_e2e:.1f}x real time')
    print(f'  per-sample kernel vs numpy loop: max |du| / max |u| = {diff:.1e}')
    report['decnet_frame1'] = {
        'seconds': seconds, 'repeats': repeats, 'numpy_loop_rtf': rtf_np,
        'decnet_lms_frame1_rtf': rtf, 'ratio_vs_numpy': ratio,
        'target_ratio': TARGET_FRAME1_VS_NUMPY, 'met': ok, 'build_s': med['build'],
        'end_to_end_rtf': rtf_e2e, 'walls_s': walls, 'max_rel_diff_vs_numpy': diff}
    return ok


if __name__ == '__main__':
    raise SystemExit(main())
