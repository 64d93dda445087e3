"""The ROS side of the ``anc`` command: ``launch``, ``param``, ``lifecycle``, ``bag``,
``replay``, ``rerun``, ``analyze``. Registered into anc_core's parser through the
``anc.commands`` entry point (see setup.py), so that anc_core imports nothing of this
package. Parsing only: the work is in launcher, paramtool, lifecycle and bagcli."""

from __future__ import annotations

import sys

from anc_core.argtypes import float_in, int_in, positive_float


def register(sub, add_controller_args, controller_config):
    """Add the ROS subcommands to the ``anc`` subparsers ``sub``."""
    la = sub.add_parser('launch', help='run the ROS 2 graph (simulator + controller)')
    la.add_argument('--algorithm', default=None)
    la.add_argument('--seconds', type=float_in(0, 1e6), default=None,
                    help='session length (default 60); 0 = until stopped (Ctrl-C or SIGTERM '
                         'ends it: the report, the bag finalized, exit 0)')
    la.add_argument('--mode', choices=('lockstep', 'realtime'), default=None)
    la.add_argument('--paths', default=None)
    la.add_argument('--noise', default=None)
    la.add_argument('--secondary-model', default=None,
                    help="the controller's secondary-path model: paths (the announced set), "
                         "identify (measured by the controller) or FILE.npz (default: paths "
                         "when the controller can read the set, identify otherwise)")
    la.add_argument('--secondary-change', default=None,
                    help="the plant's secondary paths change: SPEC@S, delay:N@S or gain:DB@S")
    la.add_argument('--loudspeaker', default=None,
                    help="the plant's loudspeakers: sef:ETA2, tanh:A,B or clip:V (at the "
                         "session's reference drive; @Nx, @abs; default linear)")
    la.add_argument('--identify-seconds', type=positive_float, default=None,
                    help='start-up identification, at most (s; default 10)')
    la.add_argument('--aux-db', type=float, default=None,
                    help='auxiliary noise at the mics relative to the error level (dB)')
    la.add_argument('--lifecycle', choices=('autostart', 'manual'), default='autostart',
                    help='autostart (default): the launcher configures, then activates the '
                         'managed nodes (anc_controller) in order, and deactivates them in '
                         'reverse at the end; manual: they stay unconfigured until `anc '
                         'lifecycle set anc_controller configure`, then `activate`')
    la.add_argument('--params-file', default=None, help='ROS-format parameter YAML')
    la.add_argument('--record', default=None, help='record the session to this bag dir')
    la.add_argument('--view', action='store_true',
                    help='also start the Foxglove live view (anc_view); with --record its '
                         'derived values (running NR, spectra, drive levels) go into the bag')
    la.add_argument('--view-port', type=int, default=None,
                    help='--view: its WebSocket port (default 8765; 0: any free one)')
    la.add_argument('--io', choices=('graph', 'jack'), default='graph',
                    help='graph: the simulator node over DDS; jack: the audio node on a JACK '
                         'server, the JACK plant as the plant')
    la.add_argument('--jack-server', default='',
                    help="--io jack: 'dummy' starts a server on the dummy backend; a name "
                         "uses that running server; '' the default one")
    la.add_argument('--period', type=int, default=1024, help='--io jack, dummy server: '
                    'JACK period (device samples; at 256 and 512 the Python clients see '
                    'xruns here)')
    la.add_argument('--rate', type=int, default=48000, help='--io jack, dummy server: rate')
    la.add_argument('--frame-size', type=int_in(1, 4096), default=None,
                    help='control samples per frame (default: 32 in lockstep and with --io '
                         'jack, 6 in realtime: the latency budget of the loop)')
    la.add_argument('--split', action='store_true',
                    help='--io jack: the audio node only moves frames; the controller node '
                         'computes the drives over DDS (a frame more latency)')
    la.set_defaults(func=cmd_launch)

    vw = sub.add_parser('view', help='the Foxglove live view of a running graph or replay '
                        '(node anc_view; Ctrl-C stops it)')
    vw.add_argument('--host', default=None, help='address to bind (default 127.0.0.1)')
    vw.add_argument('--port', type=int, default=None, help='WebSocket port (default 8765)')
    vw.add_argument('--rate-hz', type=float, default=None,
                    help='NR, drive, status and events: messages per second at most (10)')
    vw.add_argument('--spectrum-hz', type=float, default=None,
                    help='spectra: messages per second at most (2)')
    vw.add_argument('--republish', action='store_true',
                    help='also publish the derived values as ROS topics (for a recorder)')
    vw.add_argument('--layout', action='store_true',
                    help='print the paths of the shipped Foxglove layouts and exit')
    vw.set_defaults(func=cmd_view)

    pa = sub.add_parser('param', help='get or set a node parameter (like ros2 param)')
    psub = pa.add_subparsers(dest='param_cmd', required=True)
    pg = psub.add_parser('get')
    pg.add_argument('node')
    pg.add_argument('name')
    ps_ = psub.add_parser('set')
    ps_.add_argument('node')
    ps_.add_argument('name')
    ps_.add_argument('value')
    pa.set_defaults(func=cmd_param)

    lc = sub.add_parser('lifecycle', help="a managed node's state and transitions (like ros2 "
                                          "lifecycle)")
    lsub = lc.add_subparsers(dest='lifecycle_cmd', required=True)
    lsub.add_parser('get', help='its state').add_argument('node')
    lsub.add_parser('list', help='the transitions valid from its state').add_argument('node')
    ls_ = lsub.add_parser('set', help='make a transition, by label')
    ls_.add_argument('node')
    ls_.add_argument('transition', help='configure, activate, deactivate, cleanup, shutdown')
    lc.add_argument('--timeout', type=float_in(0.1, 3600), default=30.0,
                    help='seconds to wait for the node and its answer (a configure may '
                         'build a controller)')
    lc.set_defaults(func=cmd_lifecycle)

    bg = sub.add_parser('bag', help='inspect or repair a recorded bag')
    bsub = bg.add_subparsers(dest='bag_cmd', required=True)
    bsub.add_parser('info', help='topics, types, counts, duration').add_argument('bag')
    bsub.add_parser('repair', help='recover the complete chunks of an interrupted '
                    'recording').add_argument('bag')
    rp = sub.add_parser('replay', help='republish a bag with its /clock (node anc_replay)')
    rp.add_argument('bag')
    rp.add_argument('--rate', type=float_in(0, 1000), default=1.0,
                    help='speed factor; 0 = unpaced')
    rp.add_argument('--pace', choices=('session', 'log'), default='session',
                    help='session (default): by the session time of the frames and /clock '
                         '(a 60-s session plays in 60 s / rate); log: by the recorded log '
                         'times (the recording\'s wall clock)')
    rp.add_argument('--topics', nargs='+', default=None)
    rp.add_argument('--loop', action='store_true')
    rr = sub.add_parser('rerun', help='re-simulate a recorded session with another '
                        'controller, on the identical noise, into a new bag')
    rr.add_argument('bag')
    rr.add_argument('--algorithm', required=True)
    rr.add_argument('--out', default=None, help='new bag (default BAG-ALGORITHM)')
    add_controller_args(rr)  # --frame-size is ignored: the recorded N is used
    an = sub.add_parser('analyze', help='NR, EMSE, switches and spectra of a recorded bag')
    an.add_argument('bag')
    an.add_argument('--out', required=True)
    an.add_argument('--wav', action='store_true', help='also write d and e per mic as WAV')

    def bags(a):
        from .bag import cli as bagcli
        a.controller_config = controller_config
        return bagcli.run(a, a.ros_args)

    for p in (bg, rp, rr, an):
        p.set_defaults(func=bags)


def cmd_launch(a) -> int:
    from . import launcher

    if a.io != 'graph':  # an I/O of another package (anc_audio: jack), by entry point
        from importlib.metadata import entry_points

        eps = {ep.name: ep for ep in entry_points(group='anc.io')}
        if a.io not in eps:
            print(f'anc: error: --io {a.io} needs the anc_audio package installed',
                  file=sys.stderr)
            return 2
        return eps[a.io].load()(a)

    sim = {'seconds': a.seconds, 'mode': a.mode, 'paths': a.paths, 'noise': a.noise,
           'secondary_change': a.secondary_change, 'loudspeaker': a.loudspeaker,
           'frame_size': a.frame_size}
    ctrl = {'algorithm': a.algorithm, 'secondary_model': a.secondary_model,
            'identify_seconds': a.identify_seconds, 'aux_db': a.aux_db}
    view = {'port': a.view_port} if a.view else None
    if a.view_port is not None and not a.view:
        print('anc: error: --view-port needs --view', file=sys.stderr)
        return 2
    return launcher.launch(sim, ctrl, a.params_file, a.ros_args, a.record, view=view,
                           lifecycle=a.lifecycle)


def cmd_view(a) -> int:
    from . import layouts, view

    if a.layout:
        for name, path in layouts.shipped().items():
            print(f'{name}: {path}')
        return 0
    params = {'host': a.host, 'port': a.port, 'rate_hz': a.rate_hz,
              'spectrum_hz': a.spectrum_hz, 'republish': a.republish or None}
    args = ['--ros-args', *[x for k, v in params.items() if v is not None
                            for x in ('-p', f'{k}:={str(v).lower() if v is True else v}')],
            *(a.ros_args or [])]
    return view.main(args=[sys.argv[0], *args])


def cmd_lifecycle(a) -> int:
    from . import lifecycle

    def run(client):
        if a.lifecycle_cmd == 'get':
            print(client.get(a.node, a.timeout))
            return 0
        if a.lifecycle_cmd == 'list':
            for label, tid, goal in client.transitions(a.node, a.timeout):
                print(f'{label} [{tid}] -> {goal}')
            return 0
        ok, why = client.set(a.node, a.transition, a.timeout)
        if ok:
            print(f'{a.node}: {a.transition}: now {client.get(a.node, a.timeout)}')
            return 0
        print(f'anc: {a.node}: {a.transition} failed: {why}', file=sys.stderr)
        return 2

    try:
        return lifecycle.with_client(run)
    except ValueError as exc:
        print(f'anc: error: {exc}', file=sys.stderr)
        return 2


def cmd_param(a) -> int:
    from . import paramtool

    try:
        if a.param_cmd == 'get':
            print(paramtool.get(a.node, a.name))
            return 0
        ok, reason = paramtool.set_(a.node, a.name, a.value)
    except RuntimeError as exc:
        print(f'anc: error: {exc}', file=sys.stderr)
        return 2
    if ok:
        print(f'set {a.node} {a.name} = {a.value}')
        return 0
    print(f'anc: {a.node} rejected {a.name} = {a.value}: {reason}', file=sys.stderr)
    return 2
