"""``docs/results.md``: every study run, its numbers in ``figures/results.json``, and the page
written from them (``tubempc results``)."""

from __future__ import annotations

import json
import math
import os
import re
import time
from pathlib import Path

from ..scenario import Scenario, build_reference, build_slip
from .common import CONTROLLERS, Progress, _artefact, _truncated, paper_scenario, run_controllers
from .comparison import compare, metrics_table
from .monte_carlo import monte_carlo
from .stress import noise_sensitivity, stress_case
from .sweeps import horizon_sweep, offline_bound_sweep


def _fmt_err(e: dict, nd: int = 3) -> str:
    return (
        f"{e['lateral_m']:+.{nd}f} m lat., {e['longitudinal_m']:+.{nd}f} m long., "
        f"{e['orientation_deg']:+.2f}° orient."
    )


def _fmt_abs(e: dict, nd: int = 3) -> str:
    return (
        f"{e['lateral_m']:.{nd}f} m / {e['longitudinal_m']:.{nd}f} m / {e['orientation_deg']:.2f}°"
    )


def _scenario_facts(s: Scenario) -> str:
    ref = build_reference(s)
    slip = build_slip(s, len(ref)).as_array()
    return (
        f"`{s.name}` (seed {s.seed}): {s.trajectory.kind} reference, {len(ref) - 1} steps of "
        f"Ts = {s.robot.Ts} s, {ref.total_distance_m:.1f} m; N = {s.horizon}; slip "
        f"{s.slip.kind}, mean {s.slip.mean:.2f} ± {s.slip.spread:.2f} (realised mean "
        f"{slip.mean():.3f}, range [{slip.min():.3f}, {slip.max():.3f}]); slip measurement noise "
        f"std {s.slip.measurement_noise_std}; pose noise std ({s.noise.state_std[0] * 1e3:g} mm, "
        f"{s.noise.state_std[1] * 1e3:g} mm, {math.degrees(s.noise.state_std[2]):.3g}°); "
        f"initial pose {tuple(round(x, 3) for x in s.initial_pose)}"
    )


def _rel(path: str, root: Path) -> str:
    """``path`` relative to the results directory (figure links, and no machine paths stored)."""
    p = Path(path)
    try:
        return p.relative_to(root).as_posix()
    except ValueError:
        return p.as_posix()


def write_results_md(
    out_dir,
    quick: bool = False,
    *,
    runs: int | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
) -> str:
    """Run every study and write ``out_dir/results.md``, figures in ``out_dir/figures``.

    The one command behind ``docs/results.md``: ``tubempc results --out docs``; ``--quick``
    uses 120-step references, fewer horizons and bounds, and 6 Monte-Carlo runs (a smoke check,
    minutes → seconds). Every number goes to ``out_dir/figures/results.json`` too.
    ``runs`` overrides the Monte-Carlo count (default 200, 6 when quick); ``workers`` the
    Monte-Carlo processes (default: up to 2). Returns the markdown text.
    """
    t_start = time.perf_counter()
    root = Path(out_dir)
    fig_dir = root / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    steps = 120 if quick else None
    runs = int(runs if runs is not None else (6 if quick else 200))
    workers = int(workers if workers is not None else max(1, min(2, os.cpu_count() or 1)))
    horizons = (1, 3, 5, 6, 10, 11, 15) if quick else tuple(range(1, 16))
    fractions = (0.05, 0.08, 0.25) if quick else (0.05, 0.08, 0.1, 0.25, 0.5, 1.0)
    sims = {"sim1": paper_scenario("challenging"), "sim2": paper_scenario("agriculture")}
    data: dict = {"quick": quick, "runs": runs}
    arts = {k: _artefact(s) for k, s in sims.items()}
    for key, s in sims.items():
        s_run = _truncated(s, steps)
        results = run_controllers(s_run, CONTROLLERS, artefact=arts[key], progress=progress)
        data[key] = {
            "facts": _scenario_facts(s_run),
            "compare": compare(
                s_run, fig_dir, artefact=arts[key], prefix=f"{key}_", results=results
            ),
            "noise": noise_sensitivity(s_run, artefact=arts[key], progress=progress)
            if key == "sim1"
            else None,
            "horizon_sweep": horizon_sweep(
                s, horizons, steps=steps, artefact=arts[key], progress=progress
            ),
            "bound_sweep": offline_bound_sweep(
                s, fractions, horizons, artefact=arts[key], progress=progress
            ),
            "monte_carlo": monte_carlo(
                s, runs, steps=steps, workers=workers, artefact=arts[key], progress=progress
            ),
        }
        for f in fig_dir.glob(f"{key}_metrics.*"):
            f.unlink()  # the tables are in results.md and results.json
    data["stress"] = stress_case(
        sims["sim1"], out_dir=fig_dir, n_figures=1, artefact=arts["sim1"], progress=progress
    )
    for key in sims:
        data[key]["compare"]["figures"] = [_rel(p, root) for p in data[key]["compare"]["figures"]]
    data["stress"]["figures"] = [_rel(p, root) for p in data["stress"]["figures"]]
    data["Ts"] = sims["sim1"].robot.Ts
    data["names"] = {k: s.name for k, s in sims.items()}
    data["wall_time_s"] = time.perf_counter() - t_start
    slim = json.loads(json.dumps(data, default=str))
    for key in sims:
        slim[key]["monte_carlo"].pop("per_run", None)
    (fig_dir / "results.json").write_text(json.dumps(slim, indent=1))
    text = _results_markdown(slim, root)
    (root / "results.md").write_text(text)
    return text


def _head(*cols: str) -> str:
    """A markdown table header (``|`` inside a cell must be written ``\\|``)."""
    return "| " + " | ".join(cols) + " |\n|" + "---|" * len(cols)


def _verdict(ok: bool | None) -> str:
    return {True: "agrees", False: "**differs**", None: "partly"}[ok]


def render_results_md(out_dir) -> str:
    """Rewrite ``out_dir/results.md`` from the stored ``out_dir/figures/results.json`` (no runs)."""
    root = Path(out_dir)
    data = json.loads((root / "figures" / "results.json").read_text())
    text = _results_markdown(data, root)
    (root / "results.md").write_text(text)
    return text


def _results_markdown(data: dict, root: Path) -> str:
    """The page: :data:`TEMPLATE` with each ``{{name}}`` filled by :data:`FIELDS`."""
    view = _View(data, root)
    return re.sub(r"\{\{(\w+)\}\}", lambda mm: FIELDS[mm.group(1)](view), _template())


def _template() -> str:
    """``results.md.in`` beside this module: the page's prose, ``{{name}}`` where a number,
    a claim or a table goes."""
    return (Path(__file__).with_name("results.md.in")).read_text()


class _View:
    """The stored studies (``results.json``) and what several claims read of them."""

    def __init__(self, data: dict, root: Path):
        self.data, self.root = data, root
        self.Ts = data["Ts"]
        self.sims = data["names"]
        self.c1, self.c2 = data["sim1"]["compare"], data["sim2"]["compare"]
        self.m1, self.m2 = self.c1["metrics"], self.c2["metrics"]
        self.v1, self.v2 = self.c1["tightened_set_volumes"], self.c2["tightened_set_volumes"]
        self.hs = {k: data[k]["horizon_sweep"]["rows"] for k in self.sims}
        self.lf_off = {k: data[k]["bound_sweep"]["largest_feasible_N"] for k in self.sims}

    def last_feasible(self, key: str, controller: str) -> int:
        """The largest N up to which every horizon of ``controller`` ran feasible with its
        sets non-empty (the closed-loop sweep)."""
        best = 0
        rows = (r for r in self.hs[key] if r["controller"] == controller)
        for r in sorted(rows, key=lambda r: r["N"]):
            if not (r["feasible"] and r["sets_nonempty"]["all"]):
                break
            best = r["N"]
        return best

    def mc_time(self, controller: str, what: str) -> float:
        return max(self.data[k]["monte_carlo"]["summary"][controller]["step_time_ms"][what]
                   for k in self.sims)  # fmt: skip


def _lateral_ratio(v: _View, stat: str, key: str) -> float:
    m = v.data[key]["compare"]["metrics"]
    return m["lf"][stat]["lateral_m"] / max(m["online"][stat]["lateral_m"], 1e-12)


# ---- the claims, one function each: a row of the claims table


def claim_1(v: _View) -> str:
    """Online tube MPC errors "almost zero"."""
    on1, on2 = v.m1["online"], v.m2["online"]
    return (
        '| 1 | online tube MPC errors "almost zero" (sim. 1 and 2) | max \\|e\\| (lat. / long. / '
        f"orient.): sim. 1 {_fmt_abs(on1['max_abs_error'])}, sim. 2 "
        f"{_fmt_abs(on2['max_abs_error'])}; RMS lat. {on1['rms_error']['lateral_m'] * 1e3:.1f} mm"
        f" and {on2['rms_error']['lateral_m'] * 1e3:.1f} mm | agrees (errors of the order of the "
        "noise, about 1 cm) |"
    )


def _claim_lf(i: int, m: dict, paper: str) -> str:
    return (
        f"| {2 + i} | LF max errors, sim. {i + 1}: {paper} | peak signed: "
        f"{_fmt_err(m['peak_signed_error'])} | **differs**: ours about "
        f"{(0.10, 0.07)[i] / max(m['max_abs_error']['lateral_m'], 1e-9):.0f}× "
        "smaller laterally (noise levels, see below) |"
    )


def claim_2(v: _View) -> str:
    """The LF's max errors in simulation 1."""
    return _claim_lf(0, v.m1["lf"], "−0.10 m lat., 0.07 m long., −3.16°")


def claim_3(v: _View) -> str:
    """The LF's max errors in simulation 2."""
    return _claim_lf(1, v.m2["lf"], "−0.07 m lat., 0.09 m long., −2.61°")


def claim_4(v: _View) -> str:
    """Online errors several times smaller than the LF's."""
    ratio1, ratio2 = (_lateral_ratio(v, "max_abs_error", k) for k in ("sim1", "sim2"))
    rr1, rr2 = (_lateral_ratio(v, "rms_error", k) for k in ("sim1", "sim2"))
    several = min(ratio1, ratio2) >= 3
    return (
        "| 4 | online errors several times smaller than the LF's | LF / online, max lateral: "
        f"{ratio1:.2f} (sim. 1), {ratio2:.2f} (sim. 2); RMS lateral {rr1:.2f}, {rr2:.2f}; "
        "longitudinal and orientation about equal | "
        f"{'agrees' if several else '**differs**: smaller, not several times'} |"
    )


def claim_5(v: _View) -> str:
    """Online tightened sets larger than the offline ones."""
    v1, v2 = v.v1, v.v2
    larger = all(
        x["online_larger_every_step"]["E_tilde"] and x["online_larger_every_step"]["U_tilde"]
        for x in (v1, v2)
    )
    return (
        "| 5 | online tightened sets larger than offline (Ẽ_N slightly, Ũ_N larger) | "
        f"vol(Ẽ_N) online/offline median {v1['ratio_online_over_offline']['E_tilde']['median']:.2f}"
        f" (sim. 1, N = {v1['N']}), {v2['ratio_online_over_offline']['E_tilde']['median']:.2f} "
        f"(sim. 2, N = {v2['N']}); area(Ũ) "
        f"{v1['ratio_online_over_offline']['U_tilde']['median']:.2f}, "
        f"{v2['ratio_online_over_offline']['U_tilde']['median']:.2f}; online larger at every "
        f"step: {'yes' if larger else 'no'} | {_verdict(larger)}"
        + (
            " (ours: Ẽ_N clearly, not slightly, larger; how much depends on the offline bound S)"
            if min(x["ratio_online_over_offline"]["E_tilde"]["median"] for x in (v1, v2)) > 1.2
            else ""
        )
        + " |"
    )


def claim_6(v: _View) -> str:
    """The offline tube MPC infeasible for N > 5."""
    off_N = {k: v.last_feasible(k, "offline") for k in v.sims}
    return (
        "| 6 | offline tube MPC infeasible for N > 5 | with S = 0.08·E feasible (closed loop, "
        f"every QP solved, sets non-empty) up to N = {off_N['sim1']} (sim. 1), {off_N['sim2']} "
        f"(sim. 2); largest feasible N against S: "
        + ", ".join(f"{f}·E → {n}" for f, n in v.lf_off["sim1"].items())
        + f" | {_verdict(off_N['sim1'] == 5 and off_N['sim2'] == 5)} (the limit is set by S, "
        "a choice the paper does not publish) |"
    )


def claim_7(v: _View) -> str:
    """The online tube MPC feasible for N > 10."""
    on_N = {k: v.last_feasible(k, "online") for k in v.sims}
    maxN = max(r["N"] for r in v.hs["sim1"])
    return (
        f"| 7 | online tube MPC feasible for N > 10 | feasible at every step for every N up to "
        f"{on_N['sim1']} (sim. 1) and {on_N['sim2']} (sim. 2) of the {maxN} tried | "
        f"{_verdict(on_N['sim1'] == maxN and on_N['sim2'] == maxN)} |"
    )


def claim_8(v: _View) -> str:
    """Computation below Ts, the online controller slightly slower than the offline one."""
    m1, m2, Ts = v.m1, v.m2, v.Ts
    on1, on2 = m1["online"], m2["online"]
    p99_on, p99_off = v.mc_time("online", "p99_max"), v.mc_time("offline", "p99_max")
    max_on, max_off, max_lf = (v.mc_time(c, "max") for c in ("online", "offline", "lf"))
    single_max = max(m[c]["step_time_ms"]["max"] for m in (m1, m2) for c in ("online", "offline"))
    slower = (
        on1["step_time_ms"]["median"] > m1["offline"]["step_time_ms"]["median"]
        and on2["step_time_ms"]["median"] > m2["offline"]["step_time_ms"]["median"]
    )
    return (
        "| 8 | computation below Ts, online slightly slower than offline | step time median / p99 "
        f"[ms], sim. 1: online {on1['step_time_ms']['median']:.2f} / "
        f"{on1['step_time_ms']['p99']:.2f}, offline "
        f"{m1['offline']['step_time_ms']['median']:.2f} / "
        f"{m1['offline']['step_time_ms']['p99']:.2f}; sim. 2: online "
        f"{on2['step_time_ms']['median']:.2f} / {on2['step_time_ms']['p99']:.2f}, offline "
        f"{m2['offline']['step_time_ms']['median']:.2f} / "
        f"{m2['offline']['step_time_ms']['p99']:.2f}; max {single_max:.1f} ms. Over all "
        f"Monte-Carlo runs (two processes in parallel): worst per-run p99 online {p99_on:.1f} ms, "
        f"offline {p99_off:.1f} ms; worst single step online {max_on:.0f} ms, offline "
        f"{max_off:.0f} ms, LF {max_lf:.0f} ms — the LF solves nothing, so single-step maxima of "
        f"that size are the machine's scheduling stalls, not the controller | "
        f"{_verdict(p99_on < Ts * 1e3 and single_max < Ts * 1e3)} (Ts = {Ts * 1e3:.0f} ms)"
        f"{'' if slower else '; online not slower in the median on both simulations'}"
        " (medians within tenths of a millisecond: which is faster varies between runs) |"
    )


def claim_9(v: _View) -> str:
    """(The tube's guarantee) no constraint violation, over the Monte-Carlo runs."""
    data = v.data
    mc_ok = all(
        data[k]["monte_carlo"]["summary"][c]["violations"]["any"] == 0
        for k in v.sims
        for c in ("online", "offline")
    )
    return (
        f"| 9 | (the tube's guarantee) no constraint violation | Monte Carlo, {data['runs']} runs "
        "per simulation: violations online / offline "
        + "; ".join(
            f"sim. {i + 1}: {data[k]['monte_carlo']['summary']['online']['violations']['any']} / "
            f"{data[k]['monte_carlo']['summary']['offline']['violations']['any']}"
            for i, k in enumerate(v.sims)
        )
        + f" | {_verdict(mc_ok)} |"
    )


CLAIMS = (claim_1, claim_2, claim_3, claim_4, claim_5, claim_6, claim_7, claim_8, claim_9)
"""The paper's claims, in the order of the claims table."""


# ---- the sections with tables


def _simulations(v: _View) -> str:
    out = []
    for i, key in enumerate(v.sims):
        c = v.data[key]["compare"]
        out.append(f"## Simulation {i + 1}: {v.sims[key]}, N = {c['horizon']}\n")
        out.append(metrics_table(c["metrics"]))
        out.append(
            "Violations count the steps whose error leaves E (state) or whose *requested* track "
            "velocity is beyond ±2 m/s (track). Step time is the controller's compute time per "
            "step on the machine that generated this page.\n"
        )
        names = ("trajectories", "errors", "tracks", "sets")
        captions = (
            f"Trajectories and slip (paper fig. {2 if i == 0 else 6})",
            f"Errors against travelled distance (fig. {3 if i == 0 else 7})",
            f"Track commands (fig. {4 if i == 0 else 8})",
            f"Tightened sets Ẽ_N, Ũ online vs offline (fig. {5 if i == 0 else 9})",
        )
        for p, cap in zip(c["figures"], captions):
            assert Path(p).stem.endswith(names[captions.index(cap)])
            out.append(f"![{cap}]({_rel(p, v.root)})\n")
        online, offline = c["metrics"]["online"], c["metrics"]["offline"]
        if abs(online["max_abs_error"]["lateral_m"] - offline["max_abs_error"]["lateral_m"]) < 1e-6:
            out.append(
                "The online and offline tube MPCs give the same trajectory here: with the nominal "
                "state re-initialised at the measurement, both solve the same nominal QP (same "
                "A_{k+i}, cost and terminal cost) and differ only in the tightened constraints, "
                "none of which binds when the errors stay at the centimetre level. The difference "
                "between the two is in the sets (figure above, claim 5) and in when they become "
                "infeasible (claims 6 and 7, the stress case).\n"
            )
    return _lines(out)


def _noise(v: _View) -> str:
    rows = v.data["sim1"]["noise"]["rows"]
    lf_lat = v.m1["lf"]["max_abs_error"]["lateral_m"]
    out = [
        f"The paper's LF lateral error in simulation 1 (0.10 m) is {0.10 / max(lf_lat, 1e-9):.0f} "
        f"times ours ({lf_lat:.3f} m). On simulation 1 we varied the noise levels and the "
        "reference, every other parameter fixed (max \\|e\\|, lateral / longitudinal / "
        "orientation):\n",
        "| slip meas. noise std | pose noise | reference | online | offline | LF |\n"
        "|---|---|---|---|---|---|",
    ]
    for j in range(0, len(rows), 3):
        grp = {r["controller"]: r for r in rows[j : j + 3]}
        r0 = rows[j]
        k = r0["state_noise_scale"]
        out.append(
            f"| {r0['slip_noise_std']:g} | {'none' if k == 0 else f'{k:g}× default'} | "
            f"{r0['reference']} | "
            + " | ".join(_fmt_abs(grp[c]["max_abs_error"]) for c in CONTROLLERS)
            + " |"
        )

    def case(sn, k, ref, c):
        for r in rows:
            key = (r["slip_noise_std"], r["state_noise_scale"], r["reference"], r["controller"])
            if key == (sn, k, ref, c):
                return r["max_abs_error"]
        return None

    base = case(0.005, 1.0, "scenario", "lf")
    s02 = case(0.02, 1.0, "scenario", "lf")
    s05 = case(0.05, 1.0, "scenario", "lf")
    x10 = case(0.005, 10.0, "scenario", "lf")
    weave = case(0.005, 1.0, "weave", "lf")
    on05 = case(0.05, 1.0, "scenario", "online")
    if None in (base, s02, s05, x10, weave, on05):
        out.append("\n(The default sensitivity cases were not all run.)\n")
        return _lines(out)
    out.append(
        "\nWhat this shows:\n\n"
        "- Without noise every controller tracks exactly: the slip-compensated set-points "
        "cancel the measured slip, and the reference is feasible. The slip profile itself "
        "(its mean, smooth or abrupt) hardly matters because the controllers see it, with a "
        "small error, at every step.\n"
        "- The errors are set mostly by the **slip measurement error**: LF max lateral error "
        f"{base['lateral_m']:.3f} m at std 0.005 (ours), {s02['lateral_m']:.3f} m and "
        f"{s02['orientation_deg']:.1f}° at std 0.02, {s05['lateral_m']:.3f} m and "
        f"{s05['orientation_deg']:.1f}° at std 0.05 — the paper's order of magnitude "
        "(0.10 m, 3.16°) lies in that range. Ten times our pose noise (1 cm, 0.5°) gives "
        f"{x10['lateral_m']:.3f} m.\n"
        "- The trajectory is not the cause: on the fast, tight-turning weave reference "
        f"(below) the LF's max lateral error is {weave['lateral_m']:.3f} m.\n\n"
        "So the paper's LF errors suggest a slip estimate a few percent off (its noise levels "
        "are not published); ours is 0.5 % off (std). With larger slip noise the online tube "
        f"MPC's lateral error is below the LF's ({on05['lateral_m']:.3f} m vs "
        f"{s05['lateral_m']:.3f} m at std 0.05), but not several times smaller: the error "
        "floor is the one-step disturbance (slip error × speed × Ts), which no feedback "
        "cancels within the step it happens in; the MPC only corrects it faster afterwards "
        "than the overdamped LF (ξ = 0.6).\n"
    )
    return _lines(out)


def _horizon_sweep(v: _View) -> str:
    hs, sims = v.hs, v.sims
    out = [
        "Closed-loop runs per N"
        + (" on 120-step references" if v.data["quick"] else " on the full references")
        + ". *feasible*: the QP solved at every step; *sets*: Ẽ_N, every Ũ and Ω ⊖ R_N "
        "non-empty at every step (exact). Cells: feasible / sets / infeasible steps / max "
        "lateral error [m] / step time p99 [ms].\n",
        "| N | "
        + " | ".join(f"sim. {i + 1} {c}" for i in range(2) for c in ("online", "offline"))
        + " |",
        "|---|" + "---|" * 4,
    ]
    for N in sorted({r["N"] for r in hs["sim1"]}):
        cells = []
        for key in sims:
            for c in ("online", "offline"):
                r = next(x for x in hs[key] if x["N"] == N and x["controller"] == c)
                cells.append(
                    f"{'yes' if r['feasible'] else 'no'} / "
                    f"{'yes' if r['sets_nonempty']['all'] else 'no'} / {r['infeasible_steps']} / "
                    f"{r['max_abs_error']['lateral_m']:.3f} / {r['step_time_ms']['p99']:.2f}"
                )
        out.append(f"| {N} | " + " | ".join(cells) + " |")
    grow = [
        max(r["max_abs_error"]["lateral_m"] for r in hs[k]
            if r["controller"] == "online" and r["N"] == n)  # fmt: skip
        for k in sims
        for n in (min(r["N"] for r in hs[k]), max(r["N"] for r in hs[k]))
    ]
    out.append(
        f"\nThe online max lateral error goes from {grow[0]:.3f} m to {grow[1]:.3f} m (sim. 1) and "
        f"from {grow[2]:.3f} m to {grow[3]:.3f} m (sim. 2) between the shortest and the longest "
        "horizon. We did not analyse it further; a likely cause is that the terminal cost Υ of the "
        "design is not the unconstrained cost-to-go of Φ, Λ, so the first move depends on N and "
        "longer horizons correct more gently."
    )
    return _lines(out)


def _bound_sweep(v: _View) -> str:
    lf_off = v.lf_off
    out = ["| f | " + " | ".join(lf_off["sim1"]) + " |\n|---|" + "---|" * len(lf_off["sim1"])]
    for i, key in enumerate(v.sims):
        out.append(f"| sim. {i + 1} | " + " | ".join(str(n) for n in lf_off[key].values()) + " |")
    fp = [r["N"] for r in v.data["sim1"]["bound_sweep"]["fixed_point"] if r["consistent"]]
    sweep = {float(f): n for f, n in lf_off["sim1"].items()}
    exact = [f for f, n in sweep.items() if n == 5]
    above = [f for f, n in sweep.items() if n > 5]
    below = [f for f, n in sweep.items() if n < 5 and (not above or f > max(above))]
    if exact:
        paper_txt = f"is reproduced exactly with f = {', '.join(f'{f:g}' for f in exact)}"
    elif above and below:
        a, c = max(above), min(below)
        paper_txt = f"falls between f = {a:g} (N ≤ {sweep[a]}) and f = {c:g} (N ≤ {sweep[c]})"
    else:
        paper_txt = "is not met by any f we tried"
    out.append(
        "\nThe self-consistent bound (the smallest box S that contains every R_i built with D(S), "
        f'`bound="fixed_point"`) exists only for N ∈ {fp or "none"}: the variation of ε over '
        "Γ is so large that D(S) outgrows S. Any S is therefore a design choice; with 0.08·E "
        f"the offline controller is feasible up to N = {sweep.get(0.08, '?')} (sim. 1) here. "
        f'The paper\'s "infeasible for N > 5" {paper_txt}: the offline horizon limit measures '
        "the choice of S (not published) more than the method. This sweep tests the QP at e = 0 "
        "on the first step only; the closed-loop sweep above, every step of the run.\n"
    )
    return _lines(out)


def _tightened_sets(v: _View) -> str:
    out = [_head("", "N", "vol(E)", "vol(Ẽ_N) online median [min, max]", "vol(Ẽ_N) offline",
                 "area(Ũ) online", "area(Ũ) offline")]  # fmt: skip
    for i, x in enumerate((v.v1, v.v2)):
        eo, ef = x["E_tilde_volume"]["online"], x["E_tilde_volume"]["offline"]
        uo, uf = x["U_tilde_area"]["online"], x["U_tilde_area"]["offline"]
        out.append(
            f"| sim. {i + 1} | {x['N']} | {x['E_volume']:.3f} | {eo['median']:.3f} "
            f"[{eo['min']:.3f}, {eo['max']:.3f}] | {ef['median']:.3f} [{ef['min']:.3f}, "
            f"{ef['max']:.3f}] | {uo['median']:.2f} [{uo['min']:.2f}, {uo['max']:.2f}] | "
            f"{uf['median']:.2f} [{uf['min']:.2f}, {uf['max']:.2f}] |"
        )
    return _lines(out)


def _stress(v: _View) -> str:
    st = v.data["stress"]
    e0 = st["initial_error"]
    out = [
        f"Simulation 1's robot and slip (mean {st['slip']['mean']:.2f}), reference "
        f"{st['reference']}"
        f"; start at x = {st['initial_pose']['x_m']} m, y = {st['initial_pose']['y_m']} m, "
        f"θ = {st['initial_pose']['theta_deg']}° (initial error {e0['longitudinal_m']:+.2f} m "
        f"long., {e0['lateral_m']:+.2f} m lat., {e0['orientation_deg']:+.1f}°: inside E). The "
        "plant clips what it applies to ±2 m/s; the table counts what the controllers *request*.\n",
        _head("controller", "N", "steps with requested \\|V\\| > 2 m/s",
              "max requested \\|V\\| [m/s]", "state violations", "infeasible / fallback steps",
              "max \\|e\\| lat. / long. / orient."),
    ]  # fmt: skip
    for r in st["runs"]:
        out.append(
            f"| {r['controller']} | {r['N'] or '–'} | {r['track_violation_steps']} | "
            f"{r['max_abs_V_requested']:.2f} | {r['state_violation_steps']} | "
            f"{r['infeasible_steps']} / {r['fallback_steps']} | {_fmt_abs(r['max_abs_error'])} |"
        )
    lf_r = next(r for r in st["runs"] if r["controller"] == "lf")
    tube_bad = sum(r["track_violation_steps"] for r in st["runs"] if r["controller"] != "lf")
    out.append(
        f"\nThe LF controller asks for {lf_r['max_abs_V_requested']:.2f} m/s "
        f"({lf_r['track_violation_steps']} step(s) beyond the limit"
        + (
            ", and its orientation error then leaves E: "
            f"{lf_r['max_abs_error']['orientation_deg']:.1f}° > 20°"
            if lf_r["state_violation_steps"]
            else ""
        )
        + f"); the tube MPCs request {'nothing' if tube_bad == 0 else f'{tube_bad} steps'} beyond "
        "it: their input sets U_k are built from the limit, for the reference, the slip estimate "
        "and every e_θ in E."
        + "".join(
            f" The offline controller at N = {r['N']} is infeasible at {r['infeasible_steps']} "
            "step(s) and runs on its fallback there."
            for r in st["runs"]
            if r["controller"] == "offline" and r["infeasible_steps"] > 0
        )
        + "\n"
    )
    for p in st["figures"]:
        out.append(f"![stress case]({_rel(p, v.root)})\n")
    return _lines(out)


def _monte_carlo(v: _View) -> str:
    data = v.data
    mc1 = data["sim1"]["monte_carlo"]
    out = [
        f"{data['runs']} seeded runs per simulation (seeds {mc1['seed0']}.."
        f"{mc1['seed0'] + data['runs'] - 1}"
        "), on the simulation's reference: run i has its own slip profile (smooth for even i, "
        "abrupt jumps for odd i, the scenario's mean and spread), its own pose and slip "
        "measurement noise, and after every step an additive pose disturbance at a random vertex "
        "of W (w1, w2 in the robot frame, rotated by the heading; w3 on the heading; "
        "`tubempc.studies.DisturbedPlant`). This comes on top of the noise and the linearisation "
        "mismatch that W is meant to cover alone, so it is harder than the guarantee assumes. "
        "Nothing is asserted; we report.\n",
        _head("", "controller", "violations state / track", "runs with any", "infeasible steps",
              "max \\|e_y\\| p50 / p90 / p99 / max [m]", "max \\|e_x\\| p50 / p99 [m]",
              "max \\|e_θ\\| p50 / p99 [°]", "RMS e_y p50 [m]", "max \\|V\\| max [m/s]",
              "step time max [ms]"),
    ]  # fmt: skip
    for i, key in enumerate(v.sims):
        mc = data[key]["monte_carlo"]
        for c in CONTROLLERS:
            sm = mc["summary"][c]
            ey, ex, et = (
                sm["max_abs_error"][k] for k in ("lateral_m", "longitudinal_m", "orientation_deg")
            )
            out.append(
                f"| sim. {i + 1} | {c} | {sm['violations']['state']} / "
                f"{sm['violations']['track_velocity']} | {sm['runs_with_violation']} | "
                f"{sm['infeasible_steps']} | {ey['p50']:.3f} / {ey['p90']:.3f} / {ey['p99']:.3f} / "
                f"{ey['max']:.3f} | {ex['p50']:.3f} / {ex['p99']:.3f} | {et['p50']:.2f} / "
                f"{et['p99']:.2f} | {sm['rms_error']['lateral_m']['p50']:.4f} | "
                f"{sm['max_abs_V_requested']['max']:.2f} | {sm['step_time_ms']['max']:.1f} |"
            )
    out.append(
        f"\nWall time: {data['sim1']['monte_carlo']['wall_time_s']:.0f} s (sim. 1) and "
        f"{data['sim2']['monte_carlo']['wall_time_s']:.0f} s (sim. 2).\n"
    )
    return _lines(out)


def _lines(parts: list[str]) -> str:
    """A section's paragraphs and rows, one per line; the template writes what follows."""
    return "\n".join(parts).removesuffix("\n")


FIELDS = {
    "quick_note": lambda v: "**quick mode** (short references, few runs), " if v.data["quick"]
    else "",
    "runs": lambda v: str(v.data["runs"]),
    "wall_time_min": lambda v: f"{v.data['wall_time_s'] / 60:.1f}",
    "facts_sim1": lambda v: v.data["sim1"]["facts"],
    "facts_sim2": lambda v: v.data["sim2"]["facts"],
    "claims": lambda v: "\n".join(claim(v) for claim in CLAIMS),
    "simulations": _simulations,
    "noise": _noise,
    "horizon_sweep": _horizon_sweep,
    "bound_sweep": _bound_sweep,
    "tightened_sets": _tightened_sets,
    "stress": _stress,
    "monte_carlo": _monte_carlo,
}
"""What fills each ``{{name}}`` of the template, from the studies' view."""
