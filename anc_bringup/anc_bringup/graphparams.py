"""The parameter tables of the graph's nodes: ``anc_sim``, ``anc_controller``,
``anc_record``, ``anc_replay`` and ``anc_view``, each
``name: (default, type, description, range)``.

One table per node, in one place: the node declares it (``params.declare``, which refuses
a name that is not in it), and ``anc launch`` checks a params file and ``-p`` against it
(names, types, ranges, the algorithm) before it starts anything or creates a bag. What a
value means beyond its type and range (a path set that exists, a checkpoint directory) is
checked by the node that uses it.
"""

from __future__ import annotations

import functools

from rcl_interfaces.msg import ParameterType

from . import qos

S, I, D, B, SA = (ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_INTEGER,
                  ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_BOOL,
                  ParameterType.PARAMETER_STRING_ARRAY)

SIM_NODE, CONTROLLER_NODE, RECORDER_NODE, REPLAY_NODE = ('anc_sim', 'anc_controller',
                                                         'anc_record', 'anc_replay')
VIEW_NODE = 'anc_view'
AUDIO_NODE = 'anc_audio'
MODES = ('lockstep', 'realtime')


def _sim() -> dict:
    from anc_core import pathsets

    return {  # every one read-only: the session's structure
        'paths': ('room', S, 'built-in path set (' + ', '.join(pathsets.BUILTIN_NAMES) +
                  ') or .npz', None),
        'noise': ('white', S, 'reference noise: white, car, tonal, wav:PATH', None),
        'fs': (0, I, 'sampling rate (Hz), checked against the path set; 0 = its own',
               (0, 192000)),
        'frame_size': (0, I, 'samples per frame N; 0 = the mode\'s default: 32 in lockstep, '
                             '6 in realtime (the loop\'s latency budget; announced on '
                             '/anc/config)', (0, 4096)),
        'mode': ('lockstep', S, 'lockstep | realtime', MODES),
        'seconds': (60.0, D, 'session length (s); 0 = run until stopped (SIGINT or SIGTERM; '
                             'keeps the last 10 minutes for the report)', (0.0, 1e6)),
        'seed': (0, I, 'seed of the reference and background noise', (0, 2 ** 31 - 1)),
        'eta_db': (-40.0, D, 'background noise power relative to each mic\'s disturbance (dB); '
                             '-200 = none', (-200.0, 0.0)),
        'scenario': ('', S, "'' or 'switch:PATHS@SECONDS': primary paths change", None),
        'secondary_change': ('', S, "'' or SPEC@SECONDS (a path set's secondary paths; "
                                    "NAME~SEED: a jittered seat), delay:N@SECONDS or "
                                    "gain:DB@SECONDS: the plant's secondary paths change", None),
        'loudspeaker': ('', S, "the plant's loudspeakers: '' (linear), sef:ETA2, tanh:A,B or "
                               "clip:V, at the session's reference drive u_ref (@Nx: N x "
                               "u_ref; @abs: as written); announced on /anc/config", None),
        'io_latency_frames': (1, I, 'realtime only: frames from the one a drive is computed '
                                    'from to the one it plays in (1: the earliest; 0: the '
                                    'per-sample model, no latency); announced on /anc/config',
                              (0, 64)),
        'clock_slip': (True, B, 'realtime only: when the simulator itself wakes more than a frame '
                                'late, its clock slips (counted) instead of playing the '
                                'overslept frames back to back', None),
        'drive_timeout_s': (5.0, D, 'lockstep: how long to wait for a drive frame',
                            (0.01, 3600.0)),
        'startup_timeout_s': (120.0, D, 'how long to wait for the controller (and its first '
                                        'drive)', (0.1, 3600.0)),
        'min_subscribers': (1, I, 'lockstep: subscribers each frame topic must have before the '
                                  'session starts (2 with a recorder)', (1, 16)),
        'monitor_frames': (256, I, 'most frames per /anc/monitor block (e, d and u as played, '
                                  'for a live view), published only while it has a '
                                  'subscriber; 0 = never', (0, 4096)),
        'monitor_hz': (20.0, D, 'most /anc/monitor blocks per second of wall time (a view\'s '
                                'load does not grow with the loop\'s speed)', (0.5, 1000.0)),
        'monitors': (0, I, 'lockstep: subscribers /anc/monitor must have before the session '
                           'starts (anc launch --view sets 1)', (0, 16)),
        'save': ('', S, 'write x, d, e, u, eta (.npz) here at the end; \'\' = no', None),
        'publish_disturbance': (True, B, 'publish /anc/disturbance (d without control; a real '
                                         'stack has none)', None),
        'max_drive_timeouts': (3, I, 'lockstep: end the session (exit 4) after this many drive '
                                     'timeouts in a row', (1, 1000000)),
        'max_drive': (0.0, D, 'drives with a larger sample are rejected; 0 = 100 x the default '
                              'output limit of the set', (0.0, 1e12)),
    }


def graph_algorithms() -> list[str]:
    """The algorithms the controller node runs (``anc_core.host``, loaded on first use)."""
    from anc_core import host

    return host.graph_algorithms()


def check_algorithm(name: str):
    """ControllerError (a ValueError) unless the controller node can run ``name``."""
    from anc_core import host

    host.check_algorithm(name)


def _controller() -> dict:
    return {
        'algorithm': ('c_fxlms', S, 'controller: ' + ', '.join(graph_algorithms()), None),
        'mu': (-1.0, D, 'step size; -1 = the default normalized step; a given mu is absolute '
                        'unless normalized', (-1.0, 100.0)),
        'L': (160, I, 'control filter taps', (1, 4096)),
        'normalized': (False, B, 'a given mu is a normalized step in [0, 2)', None),
        'leakage': (-1.0, D, 'weight leakage in [0, 1); -1 = the algorithm\'s default',
                    (-1.0, 0.999)),
        'adapt_band': ('', S, "decoupled controllers: '' = default, auto, off or LO-HI (Hz)",
                       None),
        'tau': (-1, I, 'modelling delay of decoupled controllers; -1 = default', (-1, 4096)),
        'decnet_target': ('', S, "decoupled controllers' S * decoupler: '' = default "
                                 "(decnet_lms equalize, inverse_fxlms delay), delay, "
                                 "crosstalk, allpass, equalize, auto", None),
        'decnet_update': ('', S, "decoupled controllers' LMS: '' = default (delay with the "
                                 "delay target, else decoupled), delay, decoupled, diagonal",
                          None),
        'whiten': (-1, I, 'dc_fxlms, c_fxlms: order of the reference whitening learned from '
                          'its first second; -1 = default (8), 0 = none', (-1, 64)),
        'model_dir': ('', S, "checkpoint directory; '' = the cached default (trained on first "
                             "use)", None),
        'output_limit': (0.0, D, 'drive clip; 0 = 50 x the RMS drive the path set needs',
                         (0.0, 1e12)),
        'reference_rms': (0.0, D, 'RMS of the reference; 0 = from /anc/config (1 if absent)',
                          (0.0, 1e12)),
        'guard_db': (30.0, D, 'trip when a frame\'s error power exceeds the pre-control level by '
                              'this much (dB)', (0.0, 200.0)),
        'enabled': (True, B, 'false fades the drives to zero over fade_frames (the controller '
                             'holds), true fades them back', None),
        'fade_frames': (8, I, 'frames of the enable/disable fade', (0, 100000)),
        'secondary_model': ('', S, "the secondary-path model: paths (the announced set), "
                                   "identify (measured here with auxiliary noise at start and "
                                   "tracked online), FILE.npz (a calibration or a nominal set); "
                                   "'' = paths when the announced set is readable here and "
                                   "matches its SHA-256, identify otherwise", None),
        'identify_seconds': (10.0, D, 'identify: seconds of auxiliary noise at start-up, at most',
                             (0.5, 600.0)),
        'aux_db': (-20.0, D, 'identify: auxiliary noise at the mics relative to the error level '
                             'at start-up and after a change (dB)', (-60.0, 0.0)),
    }
# What a managed node (anc_controller) declares beside its table; fixed at start.
MANAGED = {
    'autostart': (True, B, 'configure and activate by itself once /anc/config is in (as a '
                           'plain node); false: unconfigured until a lifecycle manager (anc '
                           'launch, anc lifecycle, ros2 lifecycle) brings it up', None),
}
# Declared by the controller once /anc/config is in, read-only: not settable.
CONTROLLER_SESSION = {f'session_{n}': 'read-only: set from /anc/config'
                      for n in ('fs', 'K', 'R', 'N')}

RECORDER = {
    'output': ('', S, 'bag directory to create (must not exist or be empty)', None),
    'topics': ([qos.REFERENCE, qos.ERROR, qos.DRIVE, qos.DISTURBANCE, qos.CONFIG, qos.METRICS,
                qos.DIAGNOSTICS, qos.CLOCK, qos.TRANSITIONS], SA, 'topics to record', None),
    'compression': ('zstd', S, 'chunk compression: zstd or none', ('zstd', 'none')),
    'chunk_kib': (256, I, 'chunk size in KiB', (16, 65536)),
    'queue_depth': (2000, I, 'subscription depth of the frame topics', (50, 100000)),
    'flush_period_s': (0.5, D, "interval of a flush of Python's buffer to the OS, s",
                       (0.05, 60.0)),
    'max_loss_s': (1.0, D, 'session seconds a SIGKILL may lose at most: the open chunk is '
                           'written (and fsynced) before the stamps in it span this much',
                   (0.01, 60.0)),
    'wait_for': ([''], SA, 'topics whose publishers must be matched before the other topics '
                           'are subscribed (a lockstep simulator waits for the recorder\'s '
                           'subscriptions, so nothing of the controller is missed)', None),
}

def _audio() -> dict:
    """The audio node: the controller's table (its model identified by default: there is
    no path set to read) and the sound card's side."""
    from anc_core import audio

    c = dict(_controller())
    c['secondary_model'] = ('identify',) + c['secondary_model'][1:]
    return {**c,
            'server': ('', S, "JACK server name; '' = the default server", None),
            'client_name': ('anc_audio', S, 'JACK client name', None),
            'K': (2, I, 'loudspeakers and error microphones', (1, 64)),
            'R': (1, I, 'reference sensors', (1, 16)),
            'fs': (2000, I, 'control rate (Hz); the device rate is what the server runs',
                   (100, 48000)),
            'frame_size': (32, I, 'control samples per frame (N)', (1, 4096)),
            'resampler': ('low_latency', S, 'rate conversion: ' + ', '.join(audio.QUALITIES),
                          tuple(audio.QUALITIES)),
            'mode': ('local', S, 'local: the controller runs beside the JACK cycle, in this '
                                 'process; split: the frames go out on /anc/reference and '
                                 '/anc/error and the drives come back from anc_controller on '
                                 '/anc/drive, a round trip later', ('local', 'split')),
            'compute_ms': (0.0, D, 'time a block\'s computation is given beside the JACK '
                                   'cycle (which only copies blocks), rounded up to whole '
                                   'periods, at least one; each period is one more of '
                                   'latency; 0 = one period', (0.0, 1000.0)),
            'round_trip_ms': (-1.0, D, 'split mode: time a drive has to come back over DDS, '
                                       'rounded up to whole periods (each one more period of '
                                       'latency); -1 = a frame', (-1.0, 10000.0)),
            'max_drive': (0.0, D, 'split mode: a drive with a larger sample is refused; 0 = '
                                  '1000 (JACK\'s full scale is 1)', (0.0, 1e12)),
            'capture_from': ([''], SA, "R + K source ports (references, then error mics) to "
                                       "connect to ref_i and err_k; [''] = none", None),
            'playback_to': ([''], SA, "K destination ports for spk_k; [''] = none", None),
            'seconds': (0.0, D, 'session length; 0 = until stopped', (0.0, 1e9)),
            'telemetry_frames': (512, I, 'frames the telemetry ring holds for the publisher '
                                         '(older ones are dropped and counted)', (16, 1 << 20)),
            }


VIEW = {
    'host': ('127.0.0.1', S, "address the Foxglove WebSocket server binds ('0.0.0.0': every "
                             "interface)", None),
    'port': (8765, I, 'its TCP port (0: any free one, logged and in the report)', (0, 65535)),
    'rate_hz': (10.0, D, 'NR, drive levels, status and events: messages per second at most',
                (0.1, 100.0)),
    'spectrum_hz': (2.0, D, 'spectra: messages per second at most (Welch over 2 s)',
                    (0.1, 20.0)),
    'republish': (False, B, 'also publish the derived values as ROS topics (/anc/view/nr_1s, '
                            'nr_total, emse, drive_rms, drive_peak: Float32MultiArray; '
                            '/anc/view/spectrum), so that a recorder writes them into its bag',
                  None),
    'seconds': (0.0, D, 'stop after this long (s); 0 = until stopped', (0.0, 1e9)),
}

PACES = ('session', 'log')
REPLAY = {
    'bag': ('', S, 'bag directory or .mcap file', None),
    'rate': (1.0, D, 'speed factor, 0 = unpaced', (0.0, 1000.0)),
    'pace': ('session', S, 'session: by the session time of the messages (the stamps of the '
                           'frames and /clock: a 60-s session takes 60 s / rate); log: by '
                           'their recorded log times (as recorded, wall clock)', PACES),
    'topics': ([''], SA, 'topics to play ([""] = all)', None),
    'loop': (False, B, 'repeat the bag', None),
    'wait_for_subscribers': (0, I, 'subscribers each topic needs before playing', (0, 1000)),
    'wait_timeout_s': (30.0, D, 'max wait for them', (0.0, 3600.0)),
}



@functools.cache
def _lazy(name: str):
    if name == 'SIM':
        return _sim()
    if name == 'CONTROLLER':
        return _controller()
    if name == 'AUDIO':
        return _audio()
    return {SIM_NODE: _lazy('SIM'), CONTROLLER_NODE: {**_lazy('CONTROLLER'), **MANAGED},
            RECORDER_NODE: RECORDER, REPLAY_NODE: REPLAY, VIEW_NODE: VIEW}


def __getattr__(name: str):
    """SIM, CONTROLLER and TABLES are built on first use: their descriptions name the path
    sets and algorithms of anc_core, which the recorder and replay need not load."""
    if name in ('SIM', 'CONTROLLER', 'AUDIO', 'TABLES'):
        return _lazy(name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
RESERVED = {CONTROLLER_NODE: CONTROLLER_SESSION}
# What rclpy declares on every node by itself.
RCLPY_OWN = ('use_sim_time', 'start_type_description_service')
