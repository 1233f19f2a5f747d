"""The ``tubempc`` command: one entry point, one sub-command per job.

In-process jobs (``simulate``, ``compare``, ``results``, ``bench``, ``analyze``, ``report``,
``export``) use only the core; the services (``router``, ``design``, ``plant``, ``controller``,
``recorder``, ``replay``, ``foxglove``) and the ``demo`` launcher use Zenoh through
:mod:`services.bus`.
Every sub-command has ``--help``; the ones that produce numbers have ``--json``.

Each sub-command imports the modules it runs inside its own function, on purpose: the
command line starts in ~0.1-0.3 s (``tubempc --help``, a healthcheck's ``tubempc`` call), where
importing every service with cvxpy and matplotlib first takes ~1.3-2.1 s (measured on two
machines).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from services.arguments import ScenarioAction
from tubempc.errors import TubeMPCError, cures_by_restart

__all__ = ["main", "build_parser"]


def _progress_bar(total: int, desc: str, enabled: bool = True):
    """A tqdm bar on stderr (silent when stderr is not a terminal or when disabled)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", disable=None if enabled else True, leave=False)


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False))


# --------------------------------------------------------------------------- simulate
def _kind(args):
    """The kind of run the options choose (``--system FILE``; else the robot's scenario)."""
    from tubempc import kinds

    return kinds.chosen_one(args)


def cmd_simulate(args) -> int:
    kind = _kind(args)
    metrics, warned = kind.simulate(
        args, lambda total, desc: _progress_bar(total, desc, not args.json))
    for w in warned:
        print(f"tubempc simulate: warning: {w}", file=sys.stderr)
    if args.json:
        _print_json(metrics)
    else:
        print(kind.simulation_text(metrics))
    return 0


# --------------------------------------------------------------------------- compare / results
def cmd_compare(args) -> int:
    result, text = _kind(args).comparison(args, quiet=args.json)
    if args.json:
        _print_json(result)
    else:
        print(text)
    return 0


def cmd_results(args) -> int:
    out = _kind(args).write_results(args, quick=args.quick)
    print(f"results written to {out}")
    return 0


# --------------------------------------------------------------------------- bench
def cmd_bench(args) -> int:
    from tubempc import bench

    if args.burst:  # the controller's path alone, in process
        from tubempc.bench import burst as bench_burst

        out = bench_burst.run_burst_bench(robots=args.burst, bursts=3 if args.quick else 10)
        if args.json:
            _print_json(out)
        else:
            print(bench_burst.format_burst_table(out))
        return 0
    result = bench.run_bench(quick=args.quick)
    net = None
    if args.network:
        from services import netbench

        net = netbench.run_network_bench(
            quick=args.quick,
            progress=None if args.json else (lambda s: print(s, file=sys.stderr)),
        )
        result["loop_latency_ms"] = net["loop_latency_ms"]
        result["fleet"] = net["fleet"]
        result["network"] = {
            k: net[k] for k in ("loop_latency", "step_in_process_ms", "recorder_floor", "machine",
                                "options", "scenario", "wall_time_s") if k in net
        }
    if args.json:
        _print_json(result)
    else:
        print(bench.format_table(result))
        if net is not None:
            print("\n" + netbench.format_network_table(net))
    return 0


# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tubempc",
        description="Online robust tube-based MPC for time-varying systems: simulate, "
        "benchmark, and run it as a Zenoh-networked distributed controller.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    def scenario_arg(sp):
        sp.add_argument(
            "--scenario",
            default="challenging",
            help="shipped scenario name (challenging, agriculture, smoke) or a TOML file path",
        )

    s = sub.add_parser(
        "simulate",
        help="run one controller on the robot's scenario or on a system of yours, in one process",
        description="Run one controller in one process: the robot on a scenario (--scenario, "
        "default challenging), or the online tube MPC on any LTV system described in a TOML "
        "file (--system FILE, a shipped name such as lpv2 or vehicle, or module:function; "
        "docs/systems.md).",
    )
    s.add_argument(
        "--scenario",
        default=None,
        action=ScenarioAction,
        help="shipped scenario name (challenging, agriculture, smoke) or a TOML file path "
        "(default challenging)",
    )
    s.add_argument("--system", help="a system file, a shipped system name, or module:function")
    s.add_argument("--controller", choices=("online", "offline", "lf", "nominal"),
                   default="online", help="online (the paper's), offline (the offline tube "
                   "MPC), lf (linear feedback), nominal (no tube: a system's only)")
    s.add_argument("--horizon", type=int, help="prediction horizon N (default: the file's)")
    s.add_argument("--seed", type=int, help="seed of the reference, slip and noise (robot), "
                   "of the disturbance (system; default 0)")
    s.add_argument("--steps", type=int, help="steps to simulate (system; default: the file's)")
    s.add_argument("--runs", type=int, default=1,
                   help="seeded runs from --seed on, aggregated in the output (system)")
    s.add_argument("--out", help="directory for the run's data file, metrics and figures")
    s.add_argument("--record", metavar="FILE",
                   help="also write every message of the run into a new MCAP file, as the "
                   "recorder service would (analyze, report, export and replay read it; one "
                   "run: not with --runs)")
    s.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    s.set_defaults(func=cmd_simulate)

    c = sub.add_parser(
        "compare",
        help="the online tube MPC beside its comparators, on the robot's scenario or a system",
        description="The paper's comparison in one process: on the robot's scenario (online, "
        "offline, lf), or on any system (--system FILE: online, offline, lf and the nominal "
        "MPC with no tube, over --runs seeded runs), with figures and metrics.md.",
    )
    c.add_argument("--scenario", default=None, action=ScenarioAction,
                   help="shipped scenario name or TOML file (default challenging)")
    c.add_argument("--system", help="a system file, a shipped system name, or module:function")
    c.add_argument("--runs", type=int, default=1, help="seeded runs from --seed on (system)")
    c.add_argument("--steps", type=int, help="steps per run (system; default: the file's)")
    c.add_argument("--horizon", type=int)
    c.add_argument("--seed", type=int)
    c.add_argument("--out", required=True, help="directory for figures and metrics.md")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_compare)

    r = sub.add_parser("results", help="regenerate docs/results.md: every study of the paper "
                       "(--system FILE: the same claims for any system)")
    r.add_argument("--out", default=None, help="directory for results.md and its figures "
                   "(default docs; with --system: runs/<system>-results)")
    r.add_argument("--system", help="a system file, a shipped name or module:function: its "
                   "comparison, horizon sweep and tightened-set volumes")
    r.add_argument("--quick", action="store_true", help="short runs (for a smoke check)")
    r.set_defaults(func=cmd_results)

    b = sub.add_parser("bench", help="time the online step against the polytopic route")
    b.add_argument("--quick", action="store_true", help="finish within a minute")
    b.add_argument(
        "--network",
        action="store_true",
        help="also measure the Zenoh loop latency, the fleet size "
        "and the recorder against a bare subscriber (starts processes on 127.0.0.1; about "
        "12 min, --quick about 4 min)",
    )
    b.add_argument(
        "--burst",
        type=int,
        metavar="M",
        help="only profile a controller serving a synchronous burst of M robots, stage by "
        "stage, the robots batched against each alone, and the libraries' own cost per "
        "message beside ours on its messages (in process, about 30 s for 500)",
    )
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench)

    from services import commands

    commands.add_subcommands(sub)
    try:  # analyze / report / replay / export
        from services import analysis_commands
    except ImportError:
        analysis_commands = None
    if analysis_commands is not None:
        analysis_commands.add_subcommands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        if os.environ.get("TUBEMPC_KINDS"):  # kinds of one's own (docs/kinds.md)
            # heavy (a kind imports the design's solvers): only when plug-ins are named, so a
            # service of the shipped kinds starts as fast as before
            from tubempc import kinds

            kinds.load()  # their specs and messages registered before the command runs
        return int(args.func(args) or 0)
    except TubeMPCError as e:
        print(f"tubempc {args.command}: error: {e}", file=sys.stderr)
        from services.common import EXIT_NO_RESTART, SERVICES

        if args.command in SERVICES and not cures_by_restart(e):
            return EXIT_NO_RESTART  # a supervisor does not start it again: it would fail alike
        return 1
    except OSError as e:  # a missing file, a directory given as a file, no permission, ...
        text = " ".join(str(e).split()) or type(e).__name__
        print(f"tubempc {args.command}: error: {text}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - a Zenoh error when a session opens (e.g. TLS files)
        from services.bus import ZenohError

        if not isinstance(e, ZenohError):
            raise
        print(f"tubempc {args.command}: error: zenoh: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
