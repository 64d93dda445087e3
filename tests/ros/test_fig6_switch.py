"""Fig. 6's path change in the graph: the simulator switches the primary paths at the
stated sample (inside a frame), and the closed loop equals the offline engine's."""

import numpy as np

from anc_core import engine, pathsets, plant
from anc_core.controllers import ControllerConfig

from .test_graph import run_session


def test_graph_switches_primary_paths_at_the_stated_sample(tmp_path):
    # 1.25 s = sample 2500, inside frame 78 (frames of 32): the switch is per sample
    z, rep, _ = run_session(tmp_path, {'seconds': 3.0, 'seed': 5, 'noise': 'white',
                                       'scenario': 'switch:room-moved@1.25'},
                            {'algorithm': 'c_fxlms'})
    assert rep['drive_timeouts'] == 0
    # (white noise: on car noise c_fxlms and dc_fxlms at their default steps diverge with
    # frames of 32, change or not; the guard then trips and the graph differs by design)
    room, moved = pathsets.builtin('room'), pathsets.builtin('room-moved')
    n0 = 2500
    x = z['x']
    d_room = plant.StreamingFIR(room.primary)(x)
    d_moved = plant.StreamingFIR(moved.primary)(x)
    np.testing.assert_array_equal(z['d'][:, :n0], d_room[:, :n0])
    np.testing.assert_array_equal(z['d'][:, n0:], d_moved[:, n0:])
    assert np.all(d_room[:, n0] != d_moved[:, n0])
    # the same session offline (frame 32): same signals, same errors to float32 precision
    sig = plant.make_signals(room, 'white', x.shape[1], 5, -40.0, switch=(moved, n0))
    np.testing.assert_array_equal(sig.d, z['d'])
    res = engine.run(room, 'c_fxlms', sig, ControllerConfig(), frame_size=32)
    rel = np.max(np.abs(z['e'] - res.e)) / np.sqrt(np.mean(res.e ** 2))
    assert rel < 1e-5, rel
    assert min(rep['nr_db']) > 10  # and it controls after the change


def test_deep_manc_in_the_graph_equals_the_offline_engine_across_the_switch(tmp_path):
    from anc_core.deep_manc import train

    room, moved = pathsets.builtin('room'), pathsets.builtin('room-moved')
    cfg = train.default_config(room, C=8, dilations=(1, 2, 4, 8), H=8, lstm_layers=1)
    tc = train.TrainConfig(epochs=3, steps_per_epoch=5, batch=8, T=256, ctx=64,
                           train_seconds=10.0, val_seconds=2.0)
    model, info = train.train(room, cfg, tc, progress=False)
    model_dir = train.save(model, info, room, tmp_path / 'model')
    z, rep, ctrl = run_session(tmp_path, {'seconds': 2.0, 'seed': 6, 'noise': 'car',
                                          'scenario': 'switch:room-moved@1.0'},
                               {'algorithm': 'deep_manc', 'model_dir': str(model_dir)})
    assert rep['drive_timeouts'] == 0 and ctrl[-1]['anc_controller']['guard_trips'] == 0
    sig = plant.make_signals(room, 'car', z['x'].shape[1], 6, -40.0, switch=(moved, 2000))
    np.testing.assert_array_equal(sig.d, z['d'])
    res = engine.run(room, 'deep_manc', sig, ControllerConfig(model_dir=str(model_dir)),
                     frame_size=32)
    rel = np.max(np.abs(z['e'] - res.e)) / np.sqrt(np.mean(res.e ** 2))
    assert rel < 1e-4, rel  # float32 wire and float32 network
