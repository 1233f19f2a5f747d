"""The network benchmark's arithmetic (``tubempc bench --network``; ``services/netbench.py``
measures): nearest-rank percentiles, CPU per state from two snapshots, the fleet that fits a
budget, what bounds a process, and the result's tables. Pure: nothing here opens a session.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

__all__ = ["rank", "latency_summary", "cpu_per_state", "toml_value", "fit", "throughput",
           "format_network_table"]


def rank(values, q: float) -> float:
    """Nearest-rank percentile ``q`` in [0, 100] (+inf entries rank last)."""
    a = np.sort(np.asarray(values, float))
    if a.size == 0:
        return math.nan
    i = min(a.size - 1, max(0, math.ceil(q / 100.0 * a.size) - 1))
    return float(a[i])


def latency_summary(values_ms, *, lost: int = 0) -> dict:
    """``{p50, p99, max, n, lost}`` of finite samples in ms (``None`` where not finite)."""
    v = np.asarray(values_ms, float)

    def clean(x: float) -> float | None:
        return round(x, 4) if math.isfinite(x) else None

    return {
        "p50": clean(rank(v, 50)),
        "p99": clean(rank(v, 99)),
        "max": clean(float(v.max()) if v.size else math.nan),
        "n": int(v.size),
        "lost": int(lost),
    }


# --------------------------------------------------------------------------- processes
def cpu_per_state(c0: dict, c1: dict, wall_s: float, states: int) -> dict:
    """CPU ms per published state of each group, and the share of all cores used."""
    per_state: dict = {}
    total = 0.0
    for g in c0:
        if c0[g] is None or c1.get(g) is None:
            continue
        per_state[g] = round((c1[g] - c0[g]) * 1e3 / max(1, states), 4)
        total += c1[g] - c0[g]
    per_state["utilisation_of_all_cores"] = round(
        total / max(wall_s, 1e-9) / (os.cpu_count() or 1), 3
    )
    return per_state


def toml_value(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return json.dumps(v)  # numbers, bools and plain strings are the same in TOML


def fit(budget_ms: float, per_robot_ms: float) -> int:
    """How many robots of ``per_robot_ms`` fit in ``budget_ms`` (a quotient that is an
    integer up to rounding counts in full)."""
    return int(budget_ms / per_robot_ms + 1e-9)


def throughput(fleet_out: dict, Ts: float, limit_ms: float, cores: int | None = None) -> dict:
    """What bounds one process, from its largest fleet point (CPU per answered state of each
    process group, measured):

    - ``robots_in_limit_one_core``: the robots whose states one controller process can
      answer within the latency limit if it had a core to itself (a synchronous tick is
      served one robot after the other: the last command leaves after every robot's CPU);
      ``robots_in_period_one_core`` the same within one period;
    - ``robots_in_limit_all_cores``: the tick whose work in *every* process (plant and
      router, controller, recorder: ``machine_cpu_ms_per_state``) fits in the latency limit
      on all ``cores`` at once — the machine's own bound on a synchronous fleet, whatever
      the controller's share.
    """
    one = fleet_out.get("1")
    if not one or not one["points"]:
        return {}
    p = max(one["points"], key=lambda x: x["robots"])
    out: dict = {"from_point": p["robots"]}
    cpu = p.get("cpu_ms_per_state", {})
    c = cpu.get("controllers")
    if c:
        out["controller_cpu_ms_per_state"] = c
        out["robots_in_limit_one_core"] = fit(limit_ms, c)
        out["robots_in_period_one_core"] = fit(Ts * 1e3, c)
    for g in ("recorder", "bench"):
        if cpu.get(g) is not None:
            out[f"{g}_cpu_ms_per_state"] = cpu[g]
    total = sum(cpu[g] for g in ("controllers", "recorder", "bench") if cpu.get(g))
    if total > 0:
        cores = cores or os.cpu_count() or 1
        out["machine_cpu_ms_per_state"] = round(total, 4)
        out["cores"] = cores
        out["robots_in_limit_all_cores"] = fit(cores * limit_ms, total)
    last = p["from_tick_ms"]["max"]
    if last is not None and p["missed"] == 0:
        out["wall_ms_per_robot"] = round(last / p["robots"], 4)
    return out


def format_network_table(result: dict) -> str:
    """A Markdown table of :func:`services.netbench.run_network_bench`'s result."""

    def f(x) -> str:
        return "—" if x is None else f"{x:.3f}"

    lines = [
        "| case | ping 64 B p50 / p99 [ms] | loop p50 / p99 [ms] | controller step p50 / p99 "
        "[ms] | loop − step p50 / p99 [ms] | lost |",
        "|---|---|---|---|---|---|",
    ]
    for case, r in result["loop_latency"].items():
        pg, lp, st, df = r["ping_ms"], r["loop_ms"], r["step_ms"], r["loop_minus_step_ms"]
        lines.append(
            f"| {case} | {f(pg['p50'])} / {f(pg['p99'])} | {f(lp['p50'])} / {f(lp['p99'])} | "
            f"{f(st['p50'])} / {f(st['p99'])} | {f(df['p50'])} / {f(df['p99'])} | "
            f"{pg['lost']} / {lp['lost']} |"
        )
    ip = result.get("step_in_process_ms")
    if ip:
        t, pc, c = ip["tight"], ip["paced"], ip["core"]
        lines += [
            "",
            f"The same controller's step in the benchmark's process (p50 / p99): "
            f"{f(t['p50'])} / {f(t['p99'])} ms step after step, {f(pc['p50'])} / "
            f"{f(pc['p99'])} ms paced as the loop paces the service; its core's step (tube "
            f"and QP) on the same states {f(c['p50'])} / {f(c['p99'])} ms. The service's step "
            "above against the paced one is what the service adds.",
        ]
    fo = result.get("recorder_floor")
    if fo and "error" in fo:
        lines += ["", f"The recorder against a bare subscriber: not measured ({fo['error']})."]
    elif fo and fo["per_message_us"]["recorder"]:
        per = fo["per_message_us"]
        lines += [
            "",
            f"The recorder against a bare subscriber on the same {fo['ticks']} fleet ticks "
            f"({fo['messages']} messages, through the router), CPU per message [µs], by round: "
            f"recorder {', '.join(f'{x:.1f}' for x in per['recorder'])}; the bare subscriber "
            f"(Zenoh's delivery into Python: the recorder's floor) "
            f"{', '.join(f'{x:.1f}' for x in per['sink'])}; one put "
            f"{', '.join(f'{x:.1f}' for x in per['put'])}. Recorder / bare subscriber "
            f"{f(fo['recorder_over_sink'])}.",
        ]
    fl = result["fleet"]
    lines += [
        "",
        f"Fleet at Ts = {fl['Ts_s']} s, criterion p99 ≤ {fl['criterion_ms']} ms "
        f"({fl['case']}): **{fl['robots_per_process']} robots per process**"
        + "".join(
            f"; {t['robots_per_process']} {name}"
            for name, t in fl.get("cases", {}).items()
            if name != fl["case"]
        )
        + ".",
        "",
        "| case | processes | max robots | first failing | robots: latency p50 / p99 [ms], "
        "missed |",
        "|---|---|---|---|---|",
    ]
    by_case = fl.get("details_by_case") or {fl["case"]: fl["details"]}
    for name, details in by_case.items():
        for P, r in details.items():
            pts = ", ".join(
                f"{p['robots']}: {f(p['latency_ms']['p50'])} / {f(p['latency_ms']['p99'])}"
                f"{', ' + str(p['missed']) if p['missed'] else ''}"
                for p in r["points"]
            )
            first = r["first_failing"] if r["first_failing"] is not None else "— (ramp end)"
            lines.append(f"| {name} | {P} | {r['max_robots']} | {first} | {pts} |")
    for name, t in fl.get("cases", {}).items():
        te = t.get("throughput_estimate") or {}
        if "controller_cpu_ms_per_state" in te:
            lines.append(
                f"\n{name}: CPU per answered state at {te['from_point']} robots: controller "
                f"{te['controller_cpu_ms_per_state']:.3f} ms, recorder "
                f"{f(te.get('recorder_cpu_ms_per_state'))} ms, plant + router "
                f"{f(te.get('bench_cpu_ms_per_state'))} ms; in the latency limit: "
                f"{te.get('robots_in_limit_one_core', '—')} robots on a core of its own, "
                f"{te.get('robots_in_limit_all_cores', '—')} with every process's work on "
                f"{te.get('cores', '—')} cores."
            )
    return "\n".join(lines)
