"""Command-line wiring of the services: argument parsing here, the work in each ``main``.

Each sub-command imports the modules it runs inside its own function, on purpose: the
command line starts in ~0.1-0.3 s (``tubempc --help``, a healthcheck's ``tubempc`` call), where
importing every service with cvxpy and matplotlib first takes ~1.3-2.1 s (measured on two
machines).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from tubempc import kinds
from tubempc.errors import ScenarioError, TubeMPCError
from tubempc.router_log import LEVELS

from . import bus
from .arguments import ScenarioAction
from .common import add_zenoh_arguments, config_from_args, run_spec, told_run

__all__ = ["add_subcommands"]

CONTROLLER_HELP = ("the controller: the robot's online, offline or lf, a system's online, "
                   "offline, lf or nominal, or another kind's own (default: the kind's "
                   "first, online)")


def _argument(parse):
    """An argparse ``type`` from a parser that raises ValueError: its message becomes the usage
    error (argparse would print only "invalid <name> value")."""

    def convert(text: str):
        try:
            return parse(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from e

    convert.__name__ = parse.__name__
    return convert


def _fault(text: str):
    """``--fault SERVICE@SECONDS[:SIGNAL]``."""
    from .launcher import parse_fault

    return parse_fault(text)


def _role_config(text: str):
    """``--role-config ROLE=FILE``."""
    from .launcher import parse_role_config

    return parse_role_config(text)


def _host_port(text: str) -> tuple[str, int]:
    """``--foxglove [HOST:]PORT``."""
    from .foxglove import parse_host_port

    return parse_host_port(text)


def _duration(text: str) -> float:
    """A duration (in the option's unit), finite and >= 0."""
    value = float(text)
    if not 0.0 <= value < 1e6:
        raise ValueError(f"{text!r} is not a duration in [0, 1e6)")
    return value


def _count(text: str) -> int:
    """A count, at least 1."""
    value = int(text)
    if value < 1:
        raise ValueError(f"{text!r} is not a count of at least 1")
    return value


def _scenario_args(p, *, system: bool = True) -> None:
    p.add_argument("--scenario", default="challenging", action=ScenarioAction,
                   help="the robot's scenario: a shipped name or a TOML file "
                   "(default: %(default)s)")  # fmt: skip
    if system:
        p.add_argument("--system", metavar="FILE",
                       help="any system instead of the robot: a system file, a shipped name "
                       "(lpv2, vehicle) or module:function (docs/systems.md)")  # fmt: skip
        p.add_argument("--steps", type=int,
                       help="--system: steps of the run (default: the file's)")  # fmt: skip
        p.add_argument("--run", metavar="FILE", dest="run",
                       help="a run of any kind, by its description (a JSON file, as a "
                       "recording's RunInfo carries it: docs/kinds.md)")  # fmt: skip
    p.add_argument("--seed", type=int, help="override the scenario's seed (--system: the "
                   "disturbance's, default 0)")  # fmt: skip
    p.add_argument("--horizon", type=int, help="override the horizon N")


def cmd_router(args) -> int:
    from . import router

    return router.main(config_from_args(args), log_level=args.log_level)


def cmd_design(args) -> int:
    from . import design

    spec = run_spec(args)
    if args.once:
        art, cached = design.compute_once(spec, args.out, args.cache_dir)
        info = {
            "path": args.out,
            "content_hash": art.content_hash,
            "problem_hash": art.problem_hash,
            "from_cache": cached,
            "omega_facets": int(art.Omega.A.shape[0]),
            "omega_iterations": art.rpi_iterations,
        }
        print(
            json.dumps(info, indent=2)
            if args.json
            else f"design {art.content_hash[:12]} "
            f"({'cache' if cached else 'computed'}), Omega {info['omega_facets']} facets"
        )
        return 0
    design.main(config_from_args(args), spec, out=args.out, cache_dir=args.cache_dir)
    return 0


def cmd_plant(args) -> int:
    from . import plant

    stats = plant.main(config_from_args(args), run_spec(args), shards=args.shards,
                       **_plant_loop_options(args))  # fmt: skip
    print(json.dumps(stats.__dict__))
    return 0


def _ros_config(args):
    """The robot's side: ``--ros-config FILE``, or a client of ``--ros-connect``."""
    if args.ros_config:
        return bus.make_config(config_file=args.ros_config)
    return bus.make_config("client", connect=[bus.check_endpoint(args.ros_connect)])


def cmd_ros2_bridge(args) -> int:
    from . import ros2_bridge

    result = ros2_bridge.main(
        config_from_args(args),
        run_spec(args),
        ros_conf=_ros_config(args),
        mapping=args.mapping,
        wait_robot_s=args.wait_robot,
        answer_timeout_s=args.answer_timeout,
        **_plant_loop_options(args),
    )
    print(json.dumps(result))
    return 0


def cmd_ros2_robot(args) -> int:
    from . import ros2_robot

    result = ros2_robot.main(config_from_args(args), run_spec(args), mapping=args.mapping,
                             robots=args.robots, node_name=args.node)  # fmt: skip
    print(json.dumps(result))
    return 0


def cmd_ros2_capture(args) -> int:
    from tubempc.ros2.capture import check_capture

    if args.check:
        summary = check_capture(args.check)
        if args.json:
            print(json.dumps(summary))
            return 0
        print(f"{args.check}: {len(summary['nodes'])} node(s), "
              f"{len(summary['entities'])} entit(ies), {summary['other_samples']} other sample(s)")
        for e in summary["entities"]:
            print(f"  {e['kind']} {e['topic']} [{e['type']}] by {e['node']}")
        for topic, t in summary["topics"].items():
            refused = ", ".join(f"{n} {why}" for why, n in t["refused"].items()) or "none"
            print(f"  {topic} [{t['type']}]: {t['samples']} sample(s), {t['decoded']} "
                  f"decoded; refused: {refused}")
        return 0
    from . import ros2_capture

    if args.out is None:
        raise TubeMPCError("ros2-capture needs --out FILE to record, or --check FILE to read")
    result = ros2_capture.main(_ros_config(args), args.out, domain=args.domain,
                               seconds=args.seconds, max_samples=args.max_samples,
                               queue_max=args.queue_max)
    print(json.dumps(result))
    return 0


def cmd_controller(args) -> int:
    from . import controller

    if args.from_run and (kinds.chosen(args) or args.steps is not None
                          or args.seed is not None or args.horizon is not None):  # fmt: skip
        raise TubeMPCError("--from-run takes the run from the plant's announcement: give no "
                           "--scenario, --system, --steps, --seed or --horizon with it")
    options = controller.ControllerOptions(
        controller=args.controller,
        fleet_prefix=args.fleet_prefix,
        robots=[r for r in (args.robots or "").split(",") if r] or None,
        artefact_cache=args.artefact,
        design_timeout_s=args.design_timeout,
        name=args.name,
        min_batch=args.min_batch,
        gather_s=args.gather_ms * 1e-3,
        gather_max_s=args.gather_max_ms * 1e-3,
        diag_every=args.diag_every,
        burst_max_s=args.burst_max_ms * 1e-3,
        burst_part=args.burst_part,
    )
    stats = controller.main(config_from_args(args), None if args.from_run else run_spec(args),
                            options)  # fmt: skip
    print(json.dumps(stats.__dict__))
    return 0


def cmd_recorder(args) -> int:
    from . import recorder

    stats = recorder.main(config_from_args(args), **recorder.from_args(args))
    print(stats.to_json())
    return 0


def cmd_foxglove(args) -> int:
    from . import foxglove as viewer

    stats = viewer.main(
        config_from_args(args),
        host=args.host,
        port=args.port,
        spec=run_spec(args) if told_run(args) else None,
        robots=[r for r in (args.robots or "").split(",") if r],
        queue_max=args.queue_max,
        wait_viewer_s=args.wait_viewer,
        backlog=args.backlog,
        nice=args.nice,
        defer_s=args.defer_ms * 1e-3,
    )
    print(stats.to_json())
    return 0


def cmd_demo(args) -> int:
    from . import launcher

    run_spec(args)  # the run (its file read, refused with its field) before any process
    options = launcher.DemoOptions.from_args(args)
    if options.insecure and not options.connect:
        print(launcher.INSECURE_WARNING, file=sys.stderr)
    result = launcher.run_demo(options)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(launcher.summary(result))
    return 0 if result.get("ok") else 1


def add_subcommands(sub) -> None:
    """The services' sub-commands and the demo's, one parser each."""
    _add_router(sub)
    _add_design(sub)
    _add_plant(sub)
    _add_ros2_bridge(sub)
    _add_ros2_robot(sub)
    _add_ros2_capture(sub)
    _add_controller(sub)
    _add_recorder(sub)
    _add_foxglove(sub)
    _add_demo(sub)
    _add_hosts(sub)


def cmd_hosts(args) -> int:
    from . import hosts, supervisors

    topology = hosts.read_topology(args.topology)
    beside = Path(sys.executable).parent / "tubempc"  # this installation's own
    command = args.exec or (str(beside) if beside.exists() else shutil.which("tubempc"))
    if not command or not os.path.isabs(command):
        raise ScenarioError("where is the tubempc command on the hosts? --exec /ABS/PATH",
                            field="exec")  # fmt: skip
    out = Path(args.out)
    files = hosts.write_hosts(out, topology, Path(args.certs))
    supervised = supervisors.write_supervision(out, topology, str(Path(command).absolute()))
    summary = {h: {"secrets": {k: str(v) for k, v in f.items()},
                   "supervision": [str(p) for p in supervised[h]]}
               for h, f in files.items()}  # fmt: skip
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for h in topology:
            links = ", ".join(f"connects to {p} ({e})" for p, e in h.connect.items())
            units = [p.name for p in supervised[h.name] if p.suffix == ".service"]
            print(f"{h.name}: {out / h.name}/ — roles "
                  f"{', '.join(r for r in files[h.name] if r != 'router')}"
                  f"{'; ' + links if links else ''}; units {', '.join(units)}")  # fmt: skip
    return 0


def _add_hosts(sub) -> None:
    """`tubempc hosts`."""
    p = sub.add_parser(
        "hosts",
        help="the secrets of a deployment across hosts: a router per host, linked by mutual "
        "TLS (docs/deployment.md)",
    )
    p.add_argument("topology", help="the hosts (TOML: roles, listen, link_listen, connect, "
                   "fleet per host)")  # fmt: skip
    p.add_argument("--certs", required=True,
                   help="the certificates' directory (deploy/security/make-certs.sh with "
                   "ROUTERS=\"<host>-router ...\"): each host's are copied into its "
                   "secrets/")  # fmt: skip
    p.add_argument("--out", required=True,
                   help="where to write OUT/<host>/: secrets/, systemd/*.service, "
                   "compose.yaml, tubempc.env")  # fmt: skip
    p.add_argument("--exec", metavar="PATH",
                   help="the tubempc command's absolute path on the hosts, for the systemd "
                   "units (default: this one's)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the files written as JSON")
    p.set_defaults(func=cmd_hosts)


def _add_router(sub) -> None:
    """`tubempc router`."""
    p = sub.add_parser("router", help="service: a Zenoh router (routes, applies ACL/auth/TLS)")
    add_zenoh_arguments(p, default_mode="router")
    p.add_argument("--log-level", choices=LEVELS, default="info",
                   help="info (default): links opened, closed and refused (no "
                        "credentials, unknown user, wrong password) and messages the access "
                        "control denied; warn/error: Zenoh's own problems only; debug/trace: "
                        "Zenoh's whole log (RUST_LOG, when set, picks Zenoh's lines "
                        "instead)")  # fmt: skip
    p.set_defaults(func=cmd_router)


def _add_design(sub) -> None:
    """`tubempc design`."""
    p = sub.add_parser("design", help="service: compute/cache the design and serve it")
    _scenario_args(p)
    p.add_argument("--out", help="where to write the artefact (JSON)")
    p.add_argument("--cache-dir", help="design cache directory (default ~/.cache/tubempc)")
    p.add_argument("--once", action="store_true", help="compute, write --out and exit (no bus)")
    p.add_argument("--json", action="store_true", help="with --once: print a JSON summary")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_design)


def _plant_loop_args(p, *, clock: str) -> None:
    """The options of the plant's loop (`plant`, and `ros2-bridge`, which runs that loop)."""
    p.add_argument("--robots", "--agents", type=int, default=1,
                   help="number of robots r0..r{M-1} (--system: agents a0..a{M-1})")  # fmt: skip
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=clock,
                   help="lockstep: each step waits for its commands; realtime: a tick every "
                   "period (default: %(default)s)")  # fmt: skip
    p.add_argument("--speed", type=float, default=1.0, help="realtime: speed-up factor")
    p.add_argument("--step-timeout", type=float, default=5.0,
                   help="lockstep: seconds to wait for a command before the safe stop")
    p.add_argument("--watchdog", type=int, default=3,
                   help="realtime: missed periods before the safe stop")
    p.add_argument("--require", default="controller",
                   help="comma-separated services to wait for before step 0")
    p.add_argument("--wait-peers", type=float, default=60.0, help="seconds to wait for them")
    p.add_argument("--max-steps", type=int, help="stop after this many steps")


def _plant_loop_options(args) -> dict:
    """The keyword arguments of :func:`services.plant.main` of :func:`_plant_loop_args`."""
    return {
        "robots": args.robots,
        "clock": args.clock,
        "speed": args.speed,
        "step_timeout_s": args.step_timeout,
        "watchdog_periods": args.watchdog,
        "require": tuple(x for x in args.require.split(",") if x),
        "wait_peers_s": args.wait_peers,
        "max_steps": args.max_steps,
    }


def _add_plant(sub) -> None:
    """`tubempc plant`."""
    p = sub.add_parser("plant", help="service: the simulator(s) of the robot or of a system")
    _scenario_args(p)
    _plant_loop_args(p, clock="lockstep")
    p.add_argument("--shards", type=int, default=1,
                   help="name the fleet by shard for P controllers: robot j is p<j mod P>r<j>, "
                   "so that controller i serves exactly `--fleet-prefix p<i>r` (default 1: "
                   "r0..r{M-1})")  # fmt: skip
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_plant)


def _add_ros2_bridge(sub) -> None:
    """`tubempc ros2-bridge`."""
    p = sub.add_parser(
        "ros2-bridge",
        help="service: a ROS 2 robot (rmw_zenoh) as the run's plant",
        description="Drive ROS 2 robots over rmw_zenoh with nothing of ROS installed: the "
        "bridge declares its node and topics on the robot's graph, takes each robot's "
        "nav_msgs/Odometry as the run's state and sends the commands as its twist; on the "
        "tubempc bus it is the run's plant (docs/ros2.md).",
    )
    _scenario_args(p)
    p.add_argument("--mapping", metavar="FILE",
                   help="the robots' topics and the bridge's node (TOML, docs/ros2.md; "
                   "default: /odom and /cmd_vel as Twist, /<robot>/... for a fleet)")  # fmt: skip
    p.add_argument("--ros-connect", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="the robot's Zenoh router (rmw_zenohd), joined in client mode "
                   "(default: %(default)s)")  # fmt: skip
    p.add_argument("--ros-config", metavar="FILE",
                   help="a Zenoh configuration for the robot's side instead (its TLS or "
                   "credentials; mode client)")  # fmt: skip
    _plant_loop_args(p, clock="realtime")  # (lockstep: a simulator that answers each command
    # with its odometry of the next step)
    p.add_argument("--wait-robot", type=_argument(_duration), default=30.0, metavar="SECONDS",
                   help="wait this long for the robot's subscriber and first odometry "
                   "(default: %(default)s)")  # fmt: skip
    p.add_argument("--answer-timeout", type=_argument(_duration), default=5.0,
                   metavar="SECONDS", help="lockstep: wait this long for the odometry that "
                   "answers a command (default: %(default)s)")  # fmt: skip
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_ros2_bridge)


def _add_ros2_robot(sub) -> None:
    """`tubempc ros2-robot`."""
    p = sub.add_parser(
        "ros2-robot",
        help="service: the run's simulated robots as ROS 2 robots on rmw_zenoh",
        description="Serve the scenario's simulated robots on the ROS 2 graph as a robot "
        "driver would: each publishes its odometry and slip and steps once per twist on its "
        "command topic (what `tubempc ros2-bridge` drives; `demo --ros2` runs both).",
    )
    _scenario_args(p)
    p.add_argument("--mapping", metavar="FILE", help="the robots' topics (docs/ros2.md); a "
                   "simulated robot needs a slip topic")  # fmt: skip
    p.add_argument("--robots", type=int, default=1, help="number of robots r0..r{M-1}")
    p.add_argument("--node", default="tubempc_robot", help="the node's name on the graph")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_ros2_robot)


def _add_ros2_capture(sub) -> None:
    """`tubempc ros2-capture`."""
    p = sub.add_parser(
        "ros2-capture",
        help="record a ROS 2 robot's samples and graph tokens (test fixtures), or check a "
        "capture",
        description="Record every sample of a ROS 2 domain (with its rmw_zenoh attachment) "
        "and every graph token as it comes and goes into an MCAP file, joining the robot's "
        "router in client mode; --check reads a capture back through the bridge's decoders "
        "(docs/ros2.md, \"Capturing a robot\").",
    )
    p.add_argument("--out", metavar="FILE", help="the capture to write (never over a file)")
    p.add_argument("--check", metavar="FILE", help="read this capture instead: per topic its "
                   "samples decoded and refused, the graph's nodes and entities")  # fmt: skip
    p.add_argument("--ros-connect", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="the robot's Zenoh router (rmw_zenohd), joined in client mode "
                   "(default: %(default)s)")  # fmt: skip
    p.add_argument("--ros-config", metavar="FILE",
                   help="a Zenoh configuration for the robot's side instead (mode client)")
    p.add_argument("--domain", type=int, default=0, help="ROS_DOMAIN_ID (default: 0)")
    p.add_argument("--seconds", type=_argument(_duration), default=10.0,
                   help="record this long (default: %(default)s)")  # fmt: skip
    p.add_argument("--max-samples", type=int, default=100_000,
                   help="or until this many samples (default: %(default)s)")  # fmt: skip
    p.add_argument("--queue-max", type=_argument(_count), default=10_000, metavar="N",
                   help="samples and token changes waiting to be written, at most; beyond "
                   "them what comes is dropped and counted (default: %(default)s)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="--check: the summary as JSON")
    p.set_defaults(func=cmd_ros2_capture)


def _add_controller(sub) -> None:
    """`tubempc controller`."""
    p = sub.add_parser("controller",
                       help="service: the tube MPC (or the robot's LF) for a fleet")  # fmt: skip
    _scenario_args(p)
    p.add_argument("--controller", help=CONTROLLER_HELP)
    p.add_argument("--from-run", action="store_true",
                   help="take the run (the robot's scenario or the system, with its trajectory "
                   "or schedule) from the plant's announcement on the bus: no file of the "
                   "plant's is needed on this host")  # fmt: skip
    p.add_argument("--fleet-prefix", help="serve the robots whose id starts with this (one "
                   "subscription, its states queued by Zenoh)")
    p.add_argument("--robots", help="serve exactly these robots (comma-separated ids; one "
                   "subscription each); with --fleet-prefix: the prefix's robots known in "
                   "advance, their controllers built before the service starts")
    p.add_argument("--artefact", help="cached design artefact (used if the service is down)")
    p.add_argument("--design-timeout", type=float, default=60.0)
    p.add_argument("--name", help="service name (liveliness and events)")
    p.add_argument(
        "--min-batch",
        type=int,
        default=4,
        help="robots whose states arrive together are stepped as one batch (one tube "
        "computation, one block-diagonal QP) from this many on; 0 turns batching off",
    )
    p.add_argument(
        "--gather-ms",
        type=_argument(_duration),
        default=0.3,
        help="batching: after a state, wait until none came for this long before stepping "
        "[ms] (longer: bigger batches, less CPU, more latency)",
    )
    p.add_argument(
        "--gather-max-ms",
        type=_argument(_duration),
        default=3.0,
        help="batching: wait at most this long [ms]",
    )
    p.add_argument(
        "--burst-max-ms",
        type=_argument(_duration),
        default=25.0,
        help="batching: once 16 states came together, it is a synchronous tick: wait up to "
        "this long [ms] for the rest of the robots served (a 2 ms quiet gap ends it too)",
    )
    p.add_argument(
        "--burst-part",
        type=int,
        default=128,
        help="a burst is stepped in parts of this many robots, each part's commands sent "
        "as soon as it is stepped",
    )
    p.add_argument(
        "--diag-every",
        type=int,
        default=1,
        help="publish the diagnostics of every n-th command of a robot only (a large "
        "fleet's bulk observability; every command is sent); default 1: all",
    )
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_controller)


def _add_recorder(sub) -> None:
    """`tubempc recorder`."""
    from . import recorder

    p = sub.add_parser("recorder", help="service: record every message to MCAP")
    recorder.add_arguments(p)
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_recorder)


def _add_foxglove(sub) -> None:
    """`tubempc foxglove`."""
    p = sub.add_parser(
        "foxglove",
        help="service: serve the bus live to Foxglove (WebSocket, foxglove.websocket.v1)",
        description="Subscribe to every tubempc key and serve the run to Foxglove over its "
        "WebSocket protocol: the 3-D scene (robots, reference path, tubes) in Foxglove's "
        "well-known schemas and every message as JSON, the same channels as `tubempc export "
        "--format foxglove`. Open ws://HOST:PORT in Foxglove with the run's layout (`tubempc "
        "export --layout`, the demo's foxglove-layout.json; the robot's: "
        "deploy/foxglove/tubempc-layout.json). The run (--scenario, --system or --run) is "
        "taken from its run info on the bus; give it for a viewer started after that, or to "
        "advertise its channels before the first step.",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: %(default)s)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (default: %(default)s)")
    _scenario_args(p)
    p.add_argument("--robots", help="advertise these robots' channels at start (comma-separated)")
    p.add_argument(
        "--queue-max",
        type=int,
        default=1000,
        help="samples waiting for conversion before new ones are dropped (default: %(default)s)",
    )
    p.add_argument(
        "--wait-viewer",
        type=_argument(_duration),
        default=0.0,
        metavar="SECONDS",
        help="declare liveliness (which a plant requiring `foxglove` waits for) only once a "
        "client subscribed, or after this long (default: %(default)s: at once)",
    )
    p.add_argument(
        "--backlog",
        type=int,
        default=1024,
        help="messages kept per slow client before the oldest are dropped (default: %(default)s)",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=10,
        help="lower the service's CPU priority by this much, so the control loop is scheduled "
        "first on a busy machine; 0: leave it (default: %(default)s)",
    )
    p.add_argument(
        "--defer-ms",
        type=_argument(_duration),
        default=10.0,
        help="convert a sample once it is this old [ms], so that the viewer's work does not "
        "run while the controller answers the same state (default: %(default)s)",
    )
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_foxglove)


def _add_demo(sub) -> None:
    """`tubempc demo`."""
    p = sub.add_parser(
        "demo",
        help="the distributed demo: router, design, recorder, controller(s), plant",
        description="Start every service as its own process on an embedded Zenoh router, run "
        "the scenario to its end, stop them, and leave the recording, the design artefact, "
        "the metrics and the report figures in --out.",
    )
    _scenario_args(p)
    p.add_argument("--robots", "--agents", type=int, default=1,
                   help="robots r0..r{M-1} (--system: agents a0..a{M-1})")  # fmt: skip
    p.add_argument("--controllers", type=int, default=1, help="controller processes")
    p.add_argument("--controllers-from-run", action="store_true",
                   help="start the controllers with --from-run: they read the run from the "
                   "plant's announcement, as a controller on another host would")  # fmt: skip
    p.add_argument("--controller", help=CONTROLLER_HELP)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="extra endpoint of the embedded router, for outside clients",
    )
    p.add_argument(
        "--connect", metavar="ENDPOINT", help="use this external router instead of the embedded one"
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="embedded router without authentication or access control (a lab bench only: "
        "any local process can then command the robot; see docs/security.md)",
    )
    p.add_argument("--max-steps", type=int, help="stop after this many steps")
    p.add_argument("--timeout", type=float, default=900.0, help="give up after this many s")
    p.add_argument("--out", default="runs/demo",
                   help="the run's directory (default runs/demo; a previous run in it is moved "
                   "aside to <out>.<its time>, never mixed with this one or deleted)")
    p.add_argument("--no-report", action="store_true", help="skip the report figures")
    p.add_argument(
        "--router",
        choices=("embedded", "process"),
        default="embedded",
        help="the router in the launcher's process, or a supervised `tubempc router` child",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        type=_argument(_fault),
        metavar="SERVICE@SECONDS[:SIGNAL]",
        help="fault injection: signal a service (default SIGKILL) this long after the plant "
        "started, e.g. controller@3 (repeatable; see docs/reliability.md)",
    )
    p.add_argument(
        "--role-config",
        action="append",
        default=[],
        type=_argument(_role_config),
        metavar="ROLE=FILE",
        help="the Zenoh configuration of one role (launcher, plant, controller, designer, "
        "recorder), e.g. its credentials for a secured --connect router (repeatable; see "
        "docs/security.md)",
    )
    p.add_argument(
        "--hung-after",
        type=_argument(_duration),
        default=2.0,
        metavar="SECONDS",
        help="kill (then restart) a service whose liveliness token has been gone this long "
        "while its process runs (frozen, or cut off; Zenoh drops a silent service's token "
        "after its lease, 10 s by default); 0: never (default: %(default)s)",
    )
    p.add_argument(
        "--stuck-after",
        type=_argument(_duration),
        default=5.0,
        metavar="SECONDS",
        help="kill (then restart) a service whose heartbeat (from its own loop) has been silent "
        "this long while its process runs (a stuck loop); 0: never (default: %(default)s)",
    )
    p.add_argument(
        "--foxglove",
        type=_argument(_host_port),
        default=None,
        metavar="[HOST:]PORT",
        help="also start `tubempc foxglove` on this address (host 127.0.0.1 unless given): "
        "watch the run live in Foxglove",
    )
    p.add_argument(
        "--foxglove-wait",
        type=_argument(_duration),
        default=0.0,
        metavar="SECONDS",
        help="with --foxglove: the run starts once a Foxglove client subscribed, or after "
        "this long (default: %(default)s: at once)",
    )
    p.add_argument(
        "--ros2",
        action="store_true",
        help="the robots as ROS 2 robots: their simulators on rmw_zenoh (`tubempc ros2-robot`: "
        "/odom, /slip, /cmd_vel) driven through `tubempc ros2-bridge` as the run's plant "
        "(docs/ros2.md)",
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_demo)
