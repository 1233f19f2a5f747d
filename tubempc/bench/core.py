"""The core benchmark (``tubempc bench``): its scenario and data, the online step and our
tube timed alone, the design, a fleet stepped one by one against one batch, and
:func:`run_bench`, which runs every comparison (the peers, the QP solvers) in one process."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from importlib import metadata

import numpy
import numpy as np
import scipy

from ..controllers import make_controller
from ..controllers.base import Observation
from ..controllers.fleet import FleetStepper
from ..controllers.robot import OnlineTubeController, tube_config
from ..design import lyapunov_lmi, maximal_rpi, terminal_cost
from ..kinds.robot import RobotSpec
from ..robot.design import design_for, design_problem
from ..robot.error import A_matrix
from ..robot.inputs import input_set_offsets
from ..scenario import build_reference, load_scenario
from ..tube import gain_operator, reachable_tube, tightened_offsets
from ..tube_mpc import OnlineTubeMPC
from .peers import _ampyc, _hull_tube, _PeerWorker, _polytope_tube
from .qp import _clarabel_runner, _osqp_runner, _piqp_runner, _SparseQP, _time_qps

#: Largest disagreement allowed between the QP solvers' inputs ``g`` (same QP).
QP_AGREEMENT_TOL = 1e-4


def bench_scenario():
    """The benchmark's scenario: the shipped ``challenging`` (the paper's parameters)."""

    return load_scenario("challenging")


def machine_info() -> dict:
    """CPU model, cores, and the versions that matter, read now (never hard-coded)."""

    info: dict = {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(terse=True),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
    }
    try:
        info["cores_available"] = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        pass
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:  # pragma: no cover - not Linux
        pass
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):  # pragma: no cover
        pass

    for key, dist in (
        ("piqp", "piqp"),
        ("osqp", "osqp"),
        ("clarabel", "clarabel"),
        ("cdd", "pycddlib-standalone"),
    ):
        try:
            info[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:  # pragma: no cover - optional comparisons
            info[key] = None
    return info


class _Data:
    """The robot's fixed sets and a stream of realistic step inputs."""

    def __init__(self, scenario, artefact, rng: np.random.Generator, T: int, N_max: int):

        self.s, self.art = scenario, artefact
        r, sets = scenario.robot, scenario.sets
        self.Ts, self.b = r.Ts, r.b
        lo, hi = sets.gamma
        # Reference track velocities: a random walk inside Γ (a reference that turns, speeds up
        # and slows down); the slip estimate a random walk in the design slip range, held over
        # the horizon as the robot adapter does.
        v = np.empty((T + N_max, 2))
        v[0] = rng.uniform(lo, hi, 2)
        for k in range(1, len(v)):
            v[k] = np.clip(v[k - 1] + rng.normal(0.0, 0.1 * (hi - lo), 2), lo, hi)
        s_lo, s_hi = sets.design_slip_range
        slip = np.empty((T, 2))
        slip[0] = rng.uniform(s_lo, s_hi, 2)
        for k in range(1, T):
            step = rng.normal(0.0, 0.05 * (s_hi - s_lo + 1e-3), 2)
            slip[k] = np.clip(slip[k - 1] + step, s_lo, s_hi)
        self.v, self.slip = v, slip
        self.A_true = A_matrix(v[:T, 0], v[:T, 1], slip, self.Ts, self.b)
        self.T = T
        self.rng = rng
        self.E = scenario.E_half
        self.W = scenario.W_half

    def horizon_inputs(self, N: int):
        """Per step ``k``: ``A_{k..k+N-1}`` (N, 3, 3) and the 4 input offsets (N, 4)."""

        r = self.s.robot
        theta_max = float(self.E[2])
        A_all, hu_all = [], []
        for k in range(self.T):
            vr, vl = self.v[k : k + N, 0], self.v[k : k + N, 1]
            A_all.append(A_matrix(vr, vl, self.slip[k], self.Ts, self.b))
            off = input_set_offsets(vr, vl, self.slip[k], self.b, r.v_track_max, theta_max)
            hu_all.append(np.minimum(off[..., :4], off[..., 4:]))
        return A_all, hu_all


def _quantiles(samples_s) -> dict:
    a = np.asarray(samples_s, float) * 1e3
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


class _Loop:
    """The online controller at one horizon in closed loop with the error system (32),
    disturbances uniform in ``W``, a fresh initial error every 25 steps (so that constraints
    are active, not just the origin). ``run(count)`` continues the loop and records times."""

    def __init__(self, data: _Data, N: int, warmup: int = 5):

        self.data, self.N = data, N
        self.cfg = tube_config(data.s, data.art, N)
        self.ctrl = OnlineTubeMPC(self.cfg)
        self.A_all, self.hu_all = data.horizon_inputs(N)
        self.rng = np.random.default_rng(1000 + N)
        self.x = self.rng.uniform(-0.2, 0.2, 3) * data.E
        self.t = 0
        self.times, self.qp_times, self.statuses, self.iters, self.samples = [], [], [], [], []
        self.run(warmup, record=False)  # the first solve sets the solver up

    def run(self, count: int, record: bool = True) -> None:
        data, B = self.data, self.cfg.B
        for _ in range(count):
            k = self.t % data.T
            if self.t % 25 == 0:
                self.x = self.rng.uniform(-0.25, 0.25, 3) * data.E
            A_seq, hu = self.A_all[k], self.hu_all[k]
            t0 = time.perf_counter()
            res = self.ctrl.step(self.x, A_seq, hu)
            dt = time.perf_counter() - t0
            if record:
                self.times.append(dt)
                self.qp_times.append(res.qp.solve_time_s)
                self.statuses.append(res.status)
                self.iters.append(res.qp.iterations)
                if res.status == "ok" and len(self.samples) < 400:
                    self.samples.append((self.x.copy(), A_seq, hu, res.hx, res.hu, res.hf))
            w = self.rng.uniform(-1.0, 1.0, 3) * data.W
            self.x = data.A_true[k] @ self.x + B @ res.u + w
            self.t += 1


def step_in_process(scenario, artefact, fleet, n: int, pause_s: float) -> dict[str, list]:
    """The step a controller service reports (``Command.step_time_ms``: the robot's
    controller, its error, ``A`` and input sets around the core's tube and QP), in this
    process on a synthetic fleet's states (``fleet``: a
    :class:`~tubempc.bench.burst.SyntheticFleet`, one robot), ``n`` times each [ms]:

    - ``tight``: step after step, as ``tubempc bench`` times the core;
    - ``paced``: after ``pause_s`` idle, as the service sits between two states of the loop
      (``paced / tight``: what pacing alone costs a step — caches and the CPU's clock gone
      cold; the service's step against ``paced``: what the service adds);
    - ``core``: the core's step (tube and QP) of a twin controller given the same states, its
      error, ``A`` and input sets made untimed (``tight / core``: what the robot's wrapper
      costs, on the same problems — the core of ``tubempc bench`` solves others).

    Alternated step by step, so that a burst of load on the machine spoils none alone."""
    ctrl = make_controller("online", scenario, artefact)
    twin = make_controller("online", scenario, artefact)
    spec_obs = RobotSpec(scenario).observation
    fleet.restart()

    def step(core: list | None = None) -> float:
        obs = spec_obs(fleet.state("inproc", 0), ctrl.horizon)
        ms = ctrl.step(obs).step_time_s * 1e3
        e, A_seq, hu, _ = twin._step_data(obs)
        t0 = time.perf_counter()
        twin.core.step(e, A_seq, hu)
        if core is not None:
            core.append((time.perf_counter() - t0) * 1e3)
        return ms

    for _ in range(20):  # the first solves set the solvers up
        step()
    out: dict[str, list] = {"tight": [], "paced": [], "core": []}
    for _ in range(n):
        out["tight"].append(step(out["core"]))
        time.sleep(pause_s)
        out["paced"].append(step())
        step()  # (so that the next tight step follows a step)
    return out


def _our_tube(cfg, L):

    H_x, h_x = np.asarray(cfg.H_x, float), np.asarray(cfg.h_x, float)
    H_u, H_f, h_f = np.asarray(cfg.H_u, float), np.asarray(cfg.H_f, float), np.asarray(cfg.h_f)
    B, W = np.asarray(cfg.B, float), cfg.W

    def run(A_seq, hu):
        tube = reachable_tube(A_seq, B, L, W)
        return tube, tightened_offsets(tube, H_x, h_x, H_u, hu, H_f, h_f)

    return run


def _time_tube(run, A_all, hu_all, reps: int) -> list[float]:
    out = []
    n = len(A_all)
    for r in range(reps):
        A_seq, hu = A_all[r % n], hu_all[r % n]
        t0 = time.perf_counter()
        run(A_seq, hu)
        out.append(time.perf_counter() - t0)
    return out


def _design_times(scenario, reps: int) -> dict:

    p = design_problem(scenario)
    t_lmi, t_om = [], []
    lyapunov_lmi(p.A_vertices, p.B, p.Q, p.R)  # first call: imports and cvxpy compilation
    for _ in range(reps):
        t0 = time.perf_counter()
        lyapunov_lmi(p.A_vertices, p.B, p.Q, p.R)
        t_lmi.append(time.perf_counter() - t0)
    term = terminal_cost(p.A_vertices, p.B, p.Phi, p.Lambda)
    for _ in range(reps):
        t0 = time.perf_counter()
        maximal_rpi(p.A_vertices, p.X, p.W, B=p.B, gains=term.gains, U=p.U, max_iter=p.max_iter)
        t_om.append(time.perf_counter() - t0)
    return {"lmi": float(np.median(t_lmi)) * 1e3, "omega": float(np.median(t_om)) * 1e3}


def _fleet_step_times(scenario, artefact, N: int, sizes, reps: int, rng) -> dict:
    """Per-robot cost of stepping ``M`` robots: one by one against one batch (same run).

    The robot controllers stepped by :class:`tubempc.controllers.fleet.FleetStepper`
    (:func:`tubempc.controllers.robot.step_online_batch`), fed the
    same observations (``M`` robots at random points of the reference), interleaved rep by
    rep; ``max_dV`` is the largest difference of the commands.
    """

    ref = build_reference(scenario)
    T = ref.pose.shape[0] - N - 1
    out = {}
    for M in sizes:
        one = [OnlineTubeController(scenario, artefact, N) for _ in range(M)]
        many = [OnlineTubeController(scenario, artefact, N) for _ in range(M)]
        stepper = FleetStepper(min_batch=2)
        t1, t2, dV = [], [], 0.0
        for r in range(reps + 1):
            obs = []
            for _ in range(M):
                k = int(rng.integers(0, T))
                w = ref.window(k, N)
                pose = w.pose[0] + rng.normal(0.0, [0.01, 0.01, 0.01])
                obs.append(Observation(k, k * scenario.robot.Ts, pose, np.array([0.15, 0.17]), w))
            a = time.perf_counter()
            c1 = [c.step(o) for c, o in zip(one, obs)]
            b = time.perf_counter()
            c2 = stepper.step(many, obs).as_list()
            c = time.perf_counter()
            if r:  # the first round sets the solvers up
                t1.append((b - a) / M)
                t2.append((c - b) / M)
            dV = max(dV, max(float(np.max(np.abs(x.V - y.V))) for x, y in zip(c1, c2)))
        single, batched = float(np.median(t1)) * 1e6, float(np.median(t2)) * 1e6
        out[str(M)] = {
            "single_us": single,
            "batch_us": batched,
            "ratio": single / batched,
            "max_dV": dV,
        }
    return out


def run_bench(
    quick: bool = False,
    horizons=(3, 5, 10, 20, 30, 50),
    progress: Callable[[str], None] | None = None,
    *,
    steps: int | None = None,
    tube_reps: int | None = None,
    qp_samples: int | None = None,
    polytope_budget_s: float | None = None,
    design_reps: int | None = None,
    fleet_sizes: tuple[int, ...] | None = None,
    cache_dir=None,
    seed: int = 7,
) -> dict:
    """Run the benchmark; returns one JSON-able dict (module docstring for the keys).

    ``quick`` (about half a minute on a 2-core machine) lowers the repetitions and the
    polytopic time budget; the keyword arguments override single counts (the tests use tiny
    ones). ``progress(message)`` is called between the parts.
    """

    def say(msg: str) -> None:
        if progress is not None:
            progress(msg)

    horizons = tuple(int(N) for N in horizons)
    steps = steps or (60 if quick else 400)
    tube_reps = tube_reps or (100 if quick else 1000)
    qp_samples = qp_samples or (10 if quick else 40)
    budget = polytope_budget_s or (2.0 if quick else 20.0)
    design_reps = design_reps or (1 if quick else 3)
    hull_reps = 3 if quick else 10

    t_run = time.perf_counter()
    scenario = bench_scenario()
    say("design (cached if possible)")
    artefact, _ = design_for(scenario, cache_dir)
    data = _Data(scenario, artefact, np.random.default_rng(seed), T=200, N_max=max(horizons))

    out: dict = {
        "quick": bool(quick),
        "scenario": scenario.name + " (design slip range 0-0.1)",
        "horizons": list(horizons),
        "online_step_ms": {},
        "online_qp_ms": {},
        "online_ok_fraction": {},
        "qp_iterations": {},
        "tube_ms": {},
        "polytope_ms": {},
        "tube_ratio_vs_polytope": {},
        "polytope_max_diff": {},
        "hull_ms": {},
        "tube_ratio_vs_hull": {},
        "hull_max_diff": {},
        "peer_ms": {},
        "tube_ratio_vs_peer": {},
        "peer_max_diff": {},
        "qp_ms": {},
        "qp_condensed_vs_sparse": {},
        "qp_osqp_vs_piqp": {},
        "qp_clarabel_vs_piqp": {},
        "qp_max_diff": {},
        "qp_failed": {},
    }
    # 1, 2: the online step and our tube, in rounds over all horizons, so that a burst of load
    # on a shared machine spreads over every N instead of spoiling one.
    loops = {}
    tubes, tube_times = {}, {}
    for N in horizons:
        say(f"N={N}: set-up")
        loops[N] = lp = _Loop(data, N)
        L = gain_operator(lp.cfg.B, lp.cfg.P, lp.cfg.R)
        tubes[N] = _our_tube(lp.cfg, L)
        tubes[N](lp.A_all[0], lp.hu_all[0])
        tube_times[N] = []
    rounds = 2 if quick else 5
    for r in range(rounds):
        say(f"online step and tube, round {r + 1}/{rounds}")
        for N in horizons:
            loops[N].run(max(1, steps // rounds))
            lp = loops[N]
            tube_times[N] += _time_tube(tubes[N], lp.A_all, lp.hu_all, max(1, tube_reps // rounds))
    for N in horizons:
        key, lp = str(N), loops[N]
        out["online_step_ms"][key] = _quantiles(lp.times)
        out["online_qp_ms"][key] = _quantiles(lp.qp_times)
        out["online_ok_fraction"][key] = float(np.mean([s == "ok" for s in lp.statuses]))
        out["qp_iterations"][key] = float(np.median(lp.iters))
        out["tube_ms"][key] = float(np.median(tube_times[N])) * 1e3

    polytope_over = peer_over = False
    have_peer = _ampyc() is not None
    if not have_peer:
        out["peer_ms"] = "not installed"
    peer = _PeerWorker(timeout_s=max(10.0, 5.0 * budget)) if have_peer else None
    warm_cfg = None
    try:
        for N in horizons:
            key, lp = str(N), loops[N]
            cfg, A_all, hu_all = lp.cfg, lp.A_all, lp.hu_all
            L = gain_operator(cfg.B, cfg.P, cfg.R)
            ours = tubes[N]
            t_ours = out["tube_ms"][key] * 1e-3

            say(f"N={N}: hull route")
            hull = _hull_tube(cfg, L)
            _, (hx, hu, hf) = ours(A_all[0], hu_all[0])
            hx2, hu2, hf2 = hull(A_all[0], hu_all[0])  # also the untimed first call (qhull warm-up)
            out["hull_max_diff"][key] = float(
                max(np.max(np.abs(hx - hx2)), np.max(np.abs(hu - hu2)), np.max(np.abs(hf - hf2)))
            )
            t_hull = float(np.median(_time_tube(hull, A_all[1:], hu_all[1:], hull_reps)))
            out["hull_ms"][key] = t_hull * 1e3
            out["tube_ratio_vs_hull"][key] = t_hull / t_ours

            if polytope_over:
                out["polytope_ms"][key] = "skipped"
            else:
                say(f"N={N}: polytope route (budget {budget:g} s)")
                if warm_cfg is None:  # first use of qhull/HiGHS/cdd: imports, not timed
                    warm_cfg = _polytope_tube(cfg, L, A_all[1][:2], hu_all[1][:2], budget)
                res = _polytope_tube(cfg, L, A_all[0], hu_all[0], budget)
                if res is None:
                    polytope_over = True
                    out["polytope_ms"][key] = "skipped"
                else:
                    t_poly, sup = res
                    # fast enough to repeat: median of three, on other steps' data
                    if t_poly < 0.3 * budget / 3:
                        more = [_polytope_tube(cfg, L, A_all[j], hu_all[j], budget) for j in (1, 2)]
                        t_poly = float(np.median([t_poly] + [r[0] for r in more if r is not None]))
                    out["polytope_ms"][key] = t_poly * 1e3
                    out["tube_ratio_vs_polytope"][key] = t_poly / t_ours
                    out["polytope_max_diff"][key] = float(np.max(np.abs((cfg.h_f - hf) - sup)))

            if not have_peer:
                pass
            elif peer_over:
                out["peer_ms"][key] = "skipped"
            else:
                say(f"N={N}: peer (ampyc) route (budget {budget:g} s)")
                A_c = artefact.problem.A_vertices.mean(axis=0)
                hu0 = hu_all[0][0]
                try:
                    res = peer(cfg, L, A_c, hu0, budget)
                except Exception as e:  # noqa: BLE001 - the peer's own failure: said, not fatal
                    res = f"failed: {type(e).__name__}: {e}"[:200]
                if res is None or res == "timeout":
                    peer_over = True  # (larger N take longer still)
                    out["peer_ms"][key] = "skipped"
                elif isinstance(res, str):
                    out["peer_ms"][key] = res
                else:
                    t_peer, sup = res
                    # our tube on the same, time-invariant data
                    A_ti = np.broadcast_to(A_c, (N,) + A_c.shape).copy()
                    hu_ti = np.broadcast_to(hu0, (N,) + hu0.shape).copy()
                    _, (_, _, hf_ti) = ours(A_ti, hu_ti)
                    t_ti = float(np.median(_time_tube(ours, A_ti[None], hu_ti[None], 200)))
                    out["peer_ms"][key] = t_peer * 1e3
                    out["tube_ratio_vs_peer"][key] = t_peer / t_ti
                    out["peer_max_diff"][key] = float(np.max(np.abs((cfg.h_f - hf_ti) - sup)))

            say(f"N={N}: QP solvers")
            samples = lp.samples[:qp_samples]
            if samples:
                qp = _SparseQP(cfg, N)
                runners = {
                    "piqp_sparse": _piqp_runner(cfg, N, "sparse"),
                    "piqp_condensed": _piqp_runner(cfg, N, "condensed"),
                    "osqp": _osqp_runner(qp),
                    "clarabel": _clarabel_runner(qp),
                }
                _time_qps(runners, samples[:2], 1)  # set-up solves, not timed
                times, diffs, failed = _time_qps(runners, samples, 2 if quick else 3)
                med = {k: float(np.median(v)) for k, v in times.items()}
                out["qp_ms"][key] = {k: v * 1e3 for k, v in med.items()}
                base = med["piqp_sparse"]
                out["qp_condensed_vs_sparse"][key] = med["piqp_condensed"] / base
                out["qp_osqp_vs_piqp"][key] = med["osqp"] / base
                out["qp_clarabel_vs_piqp"][key] = med["clarabel"] / base
                out["qp_max_diff"][key] = diffs
                out["qp_failed"][key] = failed
                worst = max(diffs.values())
                if worst > QP_AGREEMENT_TOL:
                    raise AssertionError(
                        f"N={N}: QP solvers disagree by {worst:.2e} > {QP_AGREEMENT_TOL:g}: {diffs}"
                    )

    finally:  # the peer's worker process ends whatever happened here
        if peer is not None:
            peer.close()
    say("fleet: robots stepped one by one and as one batch")
    fleet_sizes = fleet_sizes or ((1, 10, 100) if quick else (1, 10, 100, 500))
    out["fleet_step_us"] = {
        str(N): _fleet_step_times(
            scenario, artefact, N, fleet_sizes, 3 if quick else 7, np.random.default_rng(seed)
        )
        for N in (3, 10)
    }
    say("offline design (LMI, Omega)")
    out["design_ms"] = _design_times(scenario, design_reps)
    out["machine"] = machine_info()
    out["wall_s"] = time.perf_counter() - t_run
    return out
