"""The ``tubempc`` command: one entry point, one sub-command per job.

In-process jobs (``simulate``, ``compare``, ``results``, ``bench``, ``analyze``, ``report``,
``export``) use only the core; the services (``router``, ``design``, ``plant``, ``controller``,
``recorder``, ``replay``) and the ``demo`` launcher use Zenoh through :mod:`services.bus`.
Every sub-command has ``--help``; the ones that produce numbers have ``--json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tubempc.errors import TubeMPCError

__all__ = ["main", "build_parser"]


def _progress_bar(total: int, desc: str, enabled: bool = True):
    """A tqdm bar on stderr (silent when stderr is not a terminal or when disabled)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", disable=None if enabled else True, leave=False)


def _scenario(args):
    from tubempc.scenario import load_scenario

    return load_scenario(args.scenario)


def _with_overrides(scenario, args):
    import dataclasses

    if getattr(args, "seed", None) is not None:
        scenario = dataclasses.replace(scenario, seed=int(args.seed))
    if getattr(args, "horizon", None) is not None:
        scenario = dataclasses.replace(
            scenario, controller=dataclasses.replace(scenario.controller, N=int(args.horizon))
        )
    return scenario


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False))


# --------------------------------------------------------------------------- simulate
def cmd_simulate(args) -> int:
    from tubempc.controllers import make_controller
    from tubempc.robot.design import design_for
    from tubempc.sim import Plant, run_loop

    scenario = _with_overrides(_scenario(args), args)
    artefact = None
    if args.controller != "lf":
        artefact, _ = design_for(scenario)
    ctrl = make_controller(args.controller, scenario, artefact)
    plant = Plant(scenario)
    with _progress_bar(plant.steps, f"{scenario.name}/{args.controller}", not args.json) as bar:
        result = run_loop(plant, ctrl, progress=bar.update)
    metrics = result.metrics(scenario)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        result.save(out / f"{scenario.name}-{args.controller}.npz")
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        try:
            from tubempc.analysis.figures import plot_run
        except ImportError:  # figures are optional for a headless minimal install
            plot_run = None
        if plot_run is not None:
            metrics_paths = plot_run(result, scenario, out)
            metrics["figures"] = [str(p) for p in metrics_paths]
    if args.json:
        _print_json(metrics)
    else:
        _print_summary(metrics)
    return 0


def _print_summary(m: dict) -> None:
    mx, rms = m["max_abs_error"], m["rms_error"]
    cv = m["constraint_violations"]
    t = m["step_time_ms"]
    print(
        f"{m['controller']} on {m.get('scenario', '?')}: N={m['horizon']}, {m['steps']} steps, "
        f"{m['distance_m']:.1f} m"
    )
    print(
        f"  max |e|: {mx['longitudinal_m']:.4f} m, {mx['lateral_m']:.4f} m, "
        f"{mx['orientation_deg']:.3f} deg"
    )
    print(
        f"  rms  e : {rms['longitudinal_m']:.4f} m, {rms['lateral_m']:.4f} m, "
        f"{rms['orientation_deg']:.3f} deg"
    )
    print(
        f"  violations: state {cv['state']}, track velocity {cv['track_velocity']}; "
        f"infeasible QPs {m['infeasible_steps']}, fallbacks {m['fallback_steps']}"
    )
    print(f"  step time: median {t['median']:.3f} ms, p99 {t['p99']:.3f} ms, max {t['max']:.3f} ms")


# --------------------------------------------------------------------------- compare / results
def cmd_compare(args) -> int:
    from tubempc import studies

    scenario = _with_overrides(_scenario(args), args)
    result = studies.compare(
        scenario, args.out, progress=None if args.json else studies.tqdm_progress()
    )
    if args.json:
        _print_json(result)
    else:
        print((Path(args.out) / "metrics.md").read_text())
    return 0


def cmd_results(args) -> int:
    from tubempc import studies

    studies.write_results_md(args.out, quick=args.quick, progress=studies.tqdm_progress())
    print(f"results written to {args.out}")
    return 0


# --------------------------------------------------------------------------- bench
def cmd_bench(args) -> int:
    from tubempc import bench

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
            k: net[k] for k in ("loop_latency", "machine", "options", "scenario", "wall_time_s")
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

    s = sub.add_parser("simulate", help="run one controller on one scenario, in one process")
    scenario_arg(s)
    s.add_argument("--controller", choices=("online", "offline", "lf"), default="online")
    s.add_argument("--horizon", type=int, help="prediction horizon N (default: the scenario's)")
    s.add_argument("--seed", type=int, help="seed of the reference, slip and noise")
    s.add_argument("--out", help="directory for the run's data file, metrics and figures")
    s.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    s.set_defaults(func=cmd_simulate)

    c = sub.add_parser("compare", help="all three controllers on one scenario, with figures")
    scenario_arg(c)
    c.add_argument("--horizon", type=int)
    c.add_argument("--seed", type=int)
    c.add_argument("--out", required=True, help="directory for figures and metrics.md")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_compare)

    r = sub.add_parser("results", help="regenerate docs/results.md: every study of the paper")
    r.add_argument("--out", default="docs", help="directory for results.md and its figures")
    r.add_argument("--quick", action="store_true", help="short runs (for a smoke check)")
    r.set_defaults(func=cmd_results)

    b = sub.add_parser("bench", help="time the online step against the polytopic route")
    b.add_argument("--quick", action="store_true", help="finish within a minute")
    b.add_argument(
        "--network",
        action="store_true",
        help="also measure the Zenoh loop latency and the fleet size "
        "(starts processes on 127.0.0.1; about 12 min, --quick about 4 min)",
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
        return int(args.func(args) or 0)
    except TubeMPCError as e:
        print(f"tubempc {args.command}: error: {e}", file=sys.stderr)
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
