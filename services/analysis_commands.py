"""Command-line wiring of ``analyze``, ``report``, ``replay`` and ``export`` (argument parsing
only: the work is in :mod:`tubempc.analysis` and :mod:`services.replay`).

A missing, empty or non-MCAP file is an error (exit 1, one line on stderr); a truncated or
damaged recording is read up to its last complete chunk, with a warning on stderr saying what was
read and what was lost, and exit 0.

Each sub-command imports the modules it runs inside its own function, on purpose: the
command line starts in ~0.1-0.3 s (``tubempc --help``, a healthcheck's ``tubempc`` call), where
importing every service with cvxpy and matplotlib first takes ~1.3-2.1 s (measured on two
machines).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tubempc import kinds
from tubempc.errors import TubeMPCError
from tubempc.wire import keys
from tubempc.wire.signing import read_key

from .arguments import ScenarioAction
from .common import add_zenoh_arguments, config_from_args

__all__ = ["add_subcommands"]


def _warn(command: str, text: str) -> None:
    print(f"tubempc {command}: warning: {text}", file=sys.stderr)


KEY_BESIDE = "secrets/recording.key"
"""Where ``tubempc demo`` keeps the run's signing key, beside ``run.mcap``: ``analyze`` and
``report`` check a recording's signatures with it when no ``--key`` is given."""


def _signing_key(args) -> bytes | None:
    if getattr(args, "key", None):
        return read_key(args.key)
    beside = Path(args.recording).parent / KEY_BESIDE
    return read_key(beside) if beside.is_file() else None


def _load(args):
    """Load the recording named by ``args.recording``, warning about damage, missing info and
    a signature that does not verify."""
    from tubempc.analysis.load import check_recording, load

    run = load(check_recording(args.recording), _signing_key(args))
    rep = run.report
    if rep.signature["status"] == "tampered":
        _warn(args.command, f"{args.recording}: {rep.signature['text']}")
    if not rep.complete:
        lost = f"{rep.trailing_bytes} bytes after the last complete chunk are unreadable"
        if rep.loss_bound_s is not None:
            lost += f", at most the last {rep.loss_bound_s:g} s of messages"
        _warn(
            args.command,
            f"{args.recording} is incomplete ({rep.error or 'no footer'}): read "
            f"{rep.messages} messages spanning {run.duration_s:.3f} s, up to the last complete "
            f"chunk; lost: {lost}",
        )
    kind = kinds.chosen_one(args) if kinds.chosen(args) else None  # (two at once refused)
    if kind is not None and not run.described:  # --system FILE, --scenario NAME: the run
        steps = max((s.k for r in run.robots.values() for s in r.states), default=0)
        unsure = run.assume(kind.assumed(args, steps))
        if unsure:
            _warn(args.command, f"no single run nonce in the states of {', '.join(sorted(unsure))}"
                  ": their steps are read from the commands' own account")  # fmt: skip
    if not run.described:
        _warn(args.command, "no run info in the recording: metrics need what it ran (give "
              "--system FILE for a system's run, --scenario NAME for the robot's)")  # fmt: skip
    return run


def cmd_analyze(args) -> int:
    run = _load(args)
    summary = run.summary()
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "analysis.json").write_text(json.dumps(summary, indent=2))
        (out / "metrics.json").write_text(json.dumps(summary["metrics"], indent=2))
        from tubempc.analysis import report

        summary["figures"] = [str(p) for p in report.figures(run, out)]
    if args.report:
        from tubempc.analysis import report

        summary["report"] = str(report.write_report(run, args.report, summary))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        from tubempc.analysis.report import text_report

        print(text_report(summary))
        for key in ("report",):
            if key in summary:
                print(f"\n{key}: {summary[key]}")
    return 0


def cmd_report(args) -> int:
    from tubempc.analysis import report

    run = _load(args)
    path = report.write_report(run, args.output)
    print(f"report written to {path}")
    return 0


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def cmd_replay(args) -> int:
    if args.check:
        from . import replay

        run = _load(args)  # (warnings, and --system / --scenario for a run announced by none)
        result = replay.check(args.recording, artefact=args.artefact, controller=args.controller,
                              run=run)  # fmt: skip
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            print(
                f"{result['controller']} on '{result.get('scenario') or result.get('system')}' "
                "rerun offline "
                f"(design: {result['artefact']}"
                f"{'' if result['design_hash_matches'] else ', NOT the recorded hash'})"
            )
            for r, d in result["robots"].items():
                diffs = [f"max |Δ{k.removeprefix('max_abs_diff_')}| {v:.3g}"
                         for k, v in d.items() if k.startswith("max_abs_diff_")]  # fmt: skip
                print(f"  {r}: {d['steps']} steps, " + ", ".join(diffs)
                      + (f", resets at {d['resets']}" if d["resets"] else ""))  # fmt: skip
            print(f"largest difference from the recorded commands: {result['max_abs_diff']!r}")
        if not result["max_abs_diff"] <= args.tolerance:  # (a NaN difference fails too)
            print(
                f"tubempc replay: the rerun differs from the recorded commands by "
                f"{result['max_abs_diff']!r} > --tolerance {args.tolerance!r}",
                file=sys.stderr,
            )
            return 1
        return 0
    if not args.connect and not args.config and not args.listen:
        print("tubempc replay: error: give --connect ENDPOINT (or --check)", file=sys.stderr)
        return 2
    from . import replay

    stats = replay.main(
        config_from_args(args),
        args.recording,
        speed=args.speed,
        fast=args.fast,
        topics=args.topics or None,
        wait_subscribers_s=args.wait_subscribers,
    )
    if not stats.complete:
        _warn("replay", f"{args.recording} is incomplete ({stats.read_error}): replayed what "
              "it holds")  # fmt: skip
    if stats.skipped_topics:
        _warn("replay", f"not replayed (no tubempc key): {', '.join(stats.skipped_topics)}")
    if stats.published and not stats.matched:
        _warn("replay", f"no subscriber matched within {args.wait_subscribers} s")
    print(json.dumps(stats.__dict__) if args.json else
          f"replayed {stats.published} messages on {len(stats.channels)} channels in "
          f"{stats.duration_s:.2f} s (recorded span {stats.recorded_span_s:.2f} s)")  # fmt: skip
    return 0


def cmd_export(args) -> int:
    from tubempc.analysis import export

    if args.format == "foxglove":
        result = export.export_foxglove(args.recording, args.out, topics=args.topics or None)
    elif args.format == "ros2":
        result = export.export_ros2(args.recording, args.out, run=_load(args))
    else:
        result = export.export_csv(args.recording, args.out, topics=args.topics or None)
    if not result.source.complete:
        _warn("export", f"{args.recording} is incomplete ({result.source.error}): exported "
              f"{result.messages} messages up to its last complete chunk")  # fmt: skip
    if result.skipped:
        _warn("export", f"{result.skipped} messages did not decode and were left out")
    layout = _write_layout(args) if args.layout else None
    if args.json:
        print(json.dumps({**result.to_dict(), "layout": layout}, indent=2))
    else:
        where = (
            args.out if args.format == "foxglove" else f"{len(result.paths)} files in {args.out}"
        )
        if args.format == "ros2":
            where = f"the ROS 2 bag {args.out} ({', '.join(sorted(result.channels))})"
        print(f"exported {result.messages} messages ({args.format}) to {where}")
        if layout:
            print(f"layout written to {layout} (Foxglove: Layouts → Import from file)")
    return 0


def _write_layout(args) -> str:
    """``export --layout``: the run's kind's layout for its agents."""
    run = _load(args)
    if not run.described:
        raise TubeMPCError(f"{args.recording}: no run info, so no layout of its kind")
    agents = sorted(run.robots, key=keys.robot_order)
    layout = run.spec.foxglove_layout(agents)
    if layout is None:
        raise TubeMPCError(f"a {run.spec.noun}'s run has no Foxglove layout")
    path = Path(args.layout)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(layout, indent=2, ensure_ascii=False) + "\n")
    return str(path)


def _topics(p) -> None:
    p.add_argument("--topics", nargs="+", metavar="PATTERN", default=[],
                   help="key expressions of the channels to use, e.g. 'tubempc/*/state' "
                   "(* one chunk, ** any, $* inside a chunk); default: all")  # fmt: skip


def add_subcommands(sub) -> None:
    p = sub.add_parser("analyze", help="metrics, latency, gaps and events of a recording")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", metavar="DIR", help="write analysis.json, metrics.json and figures")
    p.add_argument("--report", metavar="FILE", help="also write the HTML report")
    p.add_argument("--scenario", action=ScenarioAction,
                   help="scenario to use when the recording has no run info")
    p.add_argument("--system", metavar="FILE", help="system to use when the recording has no "
                   "run info (a plant of one's own): a file, a shipped name or module:function")
    _key_argument(p)
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("report", help="one self-contained HTML page about a recording")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("-o", "--output", required=True, metavar="FILE.html")
    p.add_argument("--scenario", action=ScenarioAction,
                   help="scenario to use when the recording has no run info")
    p.add_argument("--system", metavar="FILE", help="system to use when the recording has no "
                   "run info (a plant of one's own): a file, a shipped name or module:function")
    _key_argument(p)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("replay", help="publish a recording onto Zenoh, or --check it offline")
    p.add_argument("recording", metavar="RUN.mcap")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="pace factor (2 = twice as fast)")
    pace.add_argument("--fast", action="store_true", help="publish as fast as possible")
    _topics(p)
    p.add_argument("--wait-subscribers", type=float, default=2.0, metavar="S",
                   help="wait up to S seconds for a subscriber before publishing")  # fmt: skip
    p.add_argument("--check", action="store_true",
                   help="no Zenoh: rerun the controller on the recorded states and report the "
                   "largest difference from the recorded commands")  # fmt: skip
    p.add_argument("--artefact", metavar="FILE", help="with --check: the design artefact")
    p.add_argument("--controller", help="with --check: override the recorded controller name")
    p.add_argument("--scenario", action=ScenarioAction,
                   help="with --check: scenario to use when the recording has no "
                   "run info")
    p.add_argument("--system", metavar="FILE", help="with --check: system to use when the "
                   "recording has no run info (a plant of one's own)")
    p.add_argument("--tolerance", type=_non_negative, default=1e-6, metavar="TOL",
                   help="with --check: exit 1 when a rerun command differs by more (default "
                   "1e-6; a lockstep run of one robot reproduces exactly, a batched fleet to the "
                   "QP tolerance, ~1e-5)")
    p.add_argument("--json", action="store_true")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("export", help="export a recording for Foxglove (JSON MCAP) or as CSV")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--format", choices=("foxglove", "csv", "ros2"), required=True,
                   help="foxglove: an MCAP for Foxglove; csv: a CSV per channel; ros2: a "
                   "rosbag2 directory (MCAP, CDR) of the run's ROS 2 messages (docs/ros2.md)")
    p.add_argument("--out", required=True, metavar="PATH",
                   help="MCAP file, CSV directory, or the bag's directory (new)")
    p.add_argument("--layout", metavar="FILE.json",
                   help="also write a Foxglove layout made for this run (its kind, its agents, "
                   "a system's own state and input names)")
    p.add_argument("--scenario", action=ScenarioAction,
                   help="--format ros2: scenario to use when the recording has "
                   "no run info")  # fmt: skip
    p.add_argument("--system", metavar="FILE", help="--format ros2: system to use when the "
                   "recording has no run info")  # fmt: skip
    _topics(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_export)


def _key_argument(p) -> None:
    p.add_argument("--key", metavar="FILE",
                   help="the run's signing key, to check the recording's signatures: verified, "
                   f"or tampered at the first record that differs (default: {KEY_BESIDE} "
                   "beside the recording, if there is one)")  # fmt: skip
