"""The ``tubempc`` command: one entry point, one sub-command per job.

In-process jobs (``simulate``, ``compare``, ``results``, ``bench``, ``analyze``, ``report``,
``export``) use only the core; the services (``router``, ``design``, ``plant``, ``controller``,
``recorder``, ``replay``, ``foxglove``) and the ``demo`` launcher use Zenoh through
:mod:`services.bus`.
Every sub-command has ``--help``; the ones that produce numbers have ``--json``.

Each sub-command imports the modules it runs inside its own function, on purpose: the
command line starts in ~0.1 s (``tubempc --help``, a healthcheck's ``tubempc`` call), where
importing every service with cvxpy and matplotlib first takes ~1.3 s.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from tubempc.errors import TubeMPCError, cures_by_restart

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
    if args.system is not None:
        return cmd_simulate_system(args)
    if args.steps is not None or args.runs != 1:
        raise TubeMPCError("--steps and --runs are options of --system runs")
    from tubempc.controllers import make_controller
    from tubempc.robot.design import design_for
    from tubempc.sim import Plant, run_loop

    if args.scenario is None:
        args.scenario = "challenging"
    from tubempc.controllers import NAMES

    if args.controller not in NAMES:
        raise TubeMPCError(f"--controller {args.controller} is a system's; the robot runs "
                           f"{', '.join(NAMES)}")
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


def cmd_simulate_system(args) -> int:
    """``simulate --system FILE``: the online tube MPC on the system's own plant."""
    import warnings

    from tubempc.artefact import cached_design
    from tubempc.systems import StartOutsideWarning, load_system, simulate_system

    if args.scenario is not None:
        raise TubeMPCError("give either --system or --scenario, not both")
    from tubempc.controllers.system import SYSTEM_CONTROLLERS

    if args.controller not in SYSTEM_CONTROLLERS:
        raise TubeMPCError(f"--controller {args.controller} is the robot's; a system runs "
                           f"{', '.join(SYSTEM_CONTROLLERS)}")
    if args.runs < 1 or (args.steps is not None and args.steps < 1):
        raise TubeMPCError("--runs and --steps must be positive")
    if args.seed is not None and args.seed < 0:
        raise TubeMPCError(f"--seed must be >= 0, got {args.seed}")
    system = load_system(args.system)
    design, cached = cached_design(system.design_problem())
    seed0 = int(args.seed or 0)
    runs, warned = [], []
    total = args.runs * (args.steps or system.steps)
    with _progress_bar(total, system.name, not args.json) as bar:
        for r in range(args.runs):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", StartOutsideWarning)
                run = simulate_system(system, design=design, horizon=args.horizon,
                                      steps=args.steps, seed=seed0 + r,
                                      progress=lambda k, T: bar.update(1),
                                      controller=args.controller)
            warned += [str(w.message) for w in caught if w.category is StartOutsideWarning]
            runs.append(run)
    metrics = runs[0].metrics()
    metrics["design"] = {
        "problem_hash": design.problem_hash,
        "omega_facets": int(design.Omega.A.shape[0]),
        "from_cache": bool(cached),
    }
    if args.runs > 1:
        metrics["runs"] = _aggregate(runs, seed0)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "run.npz", t=runs[0].t, x=runs[0].x, u=runs[0].u,
                            theta=runs[0].theta, status=runs[0].status)
        design.save(out / "design.json")
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))  # before the figures
        from tubempc.analysis.system_figures import plot_system_run

        metrics["figures"] = [str(p) for p in plot_system_run(runs[0], design, out)]
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    for w in dict.fromkeys(warned):
        print(f"tubempc simulate: warning: {w}", file=sys.stderr)
    if args.json:
        _print_json(metrics)
    else:
        _print_system_summary(metrics)
    return 0


def _aggregate(runs, seed0: int) -> dict:
    """Over seeded runs: steps with violations, infeasible QPs and fallbacks, in total."""
    ms = [r.metrics() for r in runs]
    return {
        "count": len(runs),
        "seeds": [seed0, seed0 + len(runs) - 1],
        "constraint_violations": {
            k: sum(m["constraint_violations"][k] for m in ms) for k in ("state", "input", "any")
        },
        "runs_with_violations": sum(m["constraint_violations"]["any"] > 0 for m in ms),
        "infeasible_steps": sum(m["infeasible_steps"] for m in ms),
        "fallback_steps": sum(m["fallback_steps"] for m in ms),
        "step_time_ms_median": float(np.median(np.concatenate([r.step_time_s for r in runs]))
                                     * 1e3),
    }


def _print_system_summary(m: dict) -> None:
    cv, t = m["constraint_violations"], m["step_time_ms"]
    print(f"online on {m['system']}: N={m['horizon']}, {m['steps']} steps, seed {m['seed']}, "
          f"Omega {m['design']['omega_facets']} facets")
    print("  max |x|: " + ", ".join(f"{v:.4g}" for v in m["max_abs_state"])
          + "; max |u|: " + ", ".join(f"{v:.4g}" for v in m["max_abs_input"]))
    print(f"  violations: state {cv['state']}, input {cv['input']}; "
          f"infeasible QPs {m['infeasible_steps']}, fallbacks {m['fallback_steps']}")
    print(f"  step time: median {t['median']:.3f} ms, p99 {t['p99']:.3f} ms, max {t['max']:.3f} ms")
    if "runs" in m:
        r = m["runs"]
        print(f"  {r['count']} runs (seeds {r['seeds'][0]}..{r['seeds'][1]}): "
              f"{r['constraint_violations']['any']} steps with violations in "
              f"{r['runs_with_violations']} runs, {r['infeasible_steps']} infeasible QPs")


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
    if args.system is not None:
        return cmd_compare_system(args)
    if args.runs != 1 or args.steps is not None:
        raise TubeMPCError("--runs and --steps are options of --system comparisons")
    from tubempc import studies

    if args.scenario is None:
        args.scenario = "challenging"
    scenario = _with_overrides(_scenario(args), args)
    result = studies.compare(
        scenario, args.out, progress=None if args.json else studies.tqdm_progress()
    )
    if args.json:
        _print_json(result)
    else:
        print((Path(args.out) / "metrics.md").read_text())
    return 0


def cmd_compare_system(args) -> int:
    """``compare --system FILE``: the online tube MPC and its comparators on the system."""
    from tubempc.systems import load_system
    from tubempc.systems.compare import compare_system, format_comparison

    if args.scenario is not None:
        raise TubeMPCError("give either --system or --scenario, not both")
    if args.runs < 1 or (args.steps is not None and args.steps < 1):
        raise TubeMPCError("--runs and --steps must be positive")
    system = load_system(args.system)
    say = None if args.json else (lambda name: print(f"running {name} ...", file=sys.stderr))
    result = compare_system(system, args.out, runs=args.runs, seed=int(args.seed or 0),
                            steps=args.steps, horizon=args.horizon, progress=say)  # fmt: skip
    if args.json:
        _print_json(result)
    else:
        print(format_comparison(result))
    return 0


def cmd_results(args) -> int:
    if args.system is not None:
        from tubempc.systems import load_system
        from tubempc.systems.compare import write_results

        out = args.out or f"runs/{Path(args.system).stem}-results"
        say = lambda name: print(f"running {name} ...", file=sys.stderr)  # noqa: E731
        path = write_results(load_system(args.system), out, runs=2 if args.quick else 5,
                             steps=60 if args.quick else None, progress=say)  # fmt: skip
        print(f"results written to {path}")
        return 0
    from tubempc import studies

    args.out = args.out or "docs"
    studies.write_results_md(args.out, quick=args.quick, progress=studies.tqdm_progress())
    print(f"results written to {args.out}")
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
    s.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    s.set_defaults(func=cmd_simulate)

    c = sub.add_parser(
        "compare",
        help="the online tube MPC beside its comparators, on the robot's scenario or a system",
        description="The paper's comparison in one process: on the robot's scenario (online, "
        "offline, lf), or on any system (--system FILE: online, offline, lf and the nominal "
        "MPC with no tube, over --runs seeded runs), with figures and metrics.md.",
    )
    c.add_argument("--scenario", default=None,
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
        help="also measure the Zenoh loop latency and the fleet size "
        "(starts processes on 127.0.0.1; about 12 min, --quick about 4 min)",
    )
    b.add_argument(
        "--burst",
        type=int,
        metavar="M",
        help="only profile a controller serving a synchronous burst of M robots, stage by "
        "stage, the robots batched against each alone (in process, about 20 s for 500)",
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
