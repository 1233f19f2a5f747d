"""The online tube MPC on a system's own plant, in one process.

The plant is the system's model with its true parameter schedule and a disturbance drawn in
``W`` (uniformly in a box; for an H-representation, a random convex combination of its
vertices), ``x_{k+1} = A(theta_k) x_k + B u_k + w_k``; the controller measures ``x_k`` and
``theta_k`` exactly and predicts ``theta`` over the horizon as the system says (``schedule`` or
``hold``). A seed makes a run repeatable.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .. import kinds
from ..artefact import DesignArtefact, cached_design
from ..controllers.system import SystemController
from ..controllers.system import system_controller as make_system_controller
from ..feasibility import StartOutsideWarning, is_feasible
from ..loop.lockstep import Lockstep, Record
from .description import System
from .plant import SystemPlant

__all__ = ["SystemRun", "system_controller", "simulate_system", "StartOutsideWarning"]


@dataclass(frozen=True, eq=False)
class SystemRun:
    """One simulated run of a system (arrays over steps ``k = 0..T``).

    x : (T+1, n) states; u : (T, m) applied inputs; theta : (T, p) true parameters;
    x_ref : (T+1, n), u_ref : (T, m) (zeros without a reference); status, qp_status : (T,);
    flags : (T,) comma-joined run-time flags ("" normally); step_time_s : (T,);
    tightening : (T, r_x) ``h_x - hx_N``, what the tube takes from X at the horizon's end;
    feasible_start : the nominal MPC was feasible from ``x_0``; seed; controller : its name;
    x_nominal : (T, n) the nominal state x̃_k each step's QP started from (the deviation from
    the reference; NaN where the controller has none, as the linear feedback).
    """

    system: System
    horizon: int
    seed: int
    x: np.ndarray
    u: np.ndarray
    theta: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    status: np.ndarray
    qp_status: np.ndarray
    flags: np.ndarray
    step_time_s: np.ndarray
    tightening: np.ndarray
    feasible_start: bool
    controller: str = "online"
    x_nominal: np.ndarray | None = None

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.x.shape[0]) * self.system.Ts

    def metrics(self, tol: float = 1e-9) -> dict:
        """The run's metrics: the robot's ``simulate --json`` keys that apply to any system,
        and ``max_abs_state``, ``max_abs_input``.

        ``constraint_violations`` counts steps whose state deviation ``x_k - x_ref(k)``
        (``k >= 1``) leaves ``X`` (``state``), whose input deviation leaves ``U``
        (``input``), and either (``any``, counted per step ``k = 1..T``).
        """
        S = self.system
        dx = self.x - self.x_ref
        du = self.u - self.u_ref
        T = du.shape[0]
        state_bad = ~np.asarray(S.X.contains(dx[1:], tol=tol), bool).reshape(T)
        input_bad = ~np.asarray(S.U.contains(du, tol=tol), bool).reshape(T)
        t_ms = self.step_time_s * 1e3
        flags = [f for fs in self.flags for f in fs.split(",") if f]
        return {
            "system": S.name,
            "controller": self.controller,
            "horizon": int(self.horizon),
            "steps": int(T),
            "seed": int(self.seed),
            "constraint_violations": {
                "state": int(state_bad.sum()),
                "input": int(input_bad.sum()),
                "any": int((state_bad | input_bad).sum()),
            },
            "infeasible_steps": int(np.sum((self.qp_status != "solved") & (self.qp_status != ""))),
            "fallback_steps": int(np.sum(self.status != "ok")),
            "flagged_steps": {f: flags.count(f) for f in ("outside_hull", "wide_inputs")},
            "feasible_start": bool(self.feasible_start),
            "tracks_reference": S.x_ref is not None,  # (else the deviations are x and u)
            # of the deviation from the reference (x itself without one): what X and U bound
            "max_abs_state": np.abs(dx).max(axis=0).tolist(),
            "max_abs_input": np.abs(du).max(axis=0).tolist() if T else [0.0] * S.m,
            # the stage cost of the deviations, summed: sum_k dx_k' Q dx_k + du_k' R du_k
            "cost": float(np.einsum("ki,ij,kj->", dx[:T], S.Q, dx[:T])
                          + np.einsum("ki,ij,kj->", du, S.R, du)),  # fmt: skip
            "step_time_ms": {
                "median": float(np.median(t_ms)) if T else 0.0,
                "p99": float(np.percentile(t_ms, 99)) if T else 0.0,
                "max": float(t_ms.max()) if T else 0.0,
            },
        }


def system_controller(system: System, design: DesignArtefact, horizon: int | None = None):
    """The online tube MPC of ``system`` with its design (:meth:`TubeMPCConfig.from_design`)."""
    return SystemController(system, design, horizon).core


def simulate_system(
    system: System,
    *,
    design: DesignArtefact | None = None,
    horizon: int | None = None,
    steps: int | None = None,
    seed: int = 0,
    cache_dir=None,
    progress=None,
    controller: str = "online",
    record: Record | None = None,
) -> SystemRun:
    """Run a controller of the system (``online``, the paper's, or a comparator:
    :data:`tubempc.controllers.system.SYSTEM_CONTROLLERS`) on its plant for ``steps`` steps.

    The loop of the plant service and the controller service, in one process, by their own
    rules with the wire's bytes between them (:class:`~tubempc.loop.lockstep.Lockstep`): the
    plant (:class:`~tubempc.systems.plant.SystemPlant`) publishes its state, the
    controller (:class:`~tubempc.controllers.system.SystemController`) answers, the plant
    applies the command its policy takes (one the wire refuses, a non-finite input: a safe
    stop, the reference input, while the reference waits).
    Warns :class:`StartOutsideWarning` at step 0 when ``x_0`` lies outside the nominal MPC's
    feasible set (the controller then starts on its fallbacks). ``record`` receives every
    message of the run (:func:`tubempc.loop.lockstep.recorded`: an MCAP file).
    """
    S = system.for_run(steps, horizon)  # schedules evaluated and checked over the whole run
    if design is None:
        design, _ = cached_design(S.design_problem(), cache_dir)
    N, T = S.horizon, S.steps
    ctrl = make_system_controller(controller, S, design, N)
    plant = SystemPlant(S, seed=seed)
    spec = kinds.as_spec(plant)  # (its system and seed: what a record announces)
    agent = f"{spec.agent_prefix}0"
    # (the run is the controller's own answers: no diagnostics messages needed but for a
    # record)
    loop = Lockstep(spec, {agent: plant}, {agent: ctrl}, steps=T, diagnostics=False,
                    record=record, design_hash=design.content_hash)  # fmt: skip
    feasible_start = True

    def check_start(k: int, batch) -> None:
        nonlocal feasible_start
        if k != 0 or not hasattr(ctrl, "core"):  # (a tube MPC: the linear feedback has no QP)
            return
        dx, A_seq, hu_seq, _ = ctrl.step_data(batch.observations[0])
        feasible_start = is_feasible(ctrl.core, dx, A_seq, hu_seq)
        if not feasible_start:
            warnings.warn(
                f"{S.name}: the initial state {np.round(S.x0, 6).tolist()} lies outside the "
                f"feasible set of the nominal MPC (N = {N}); the controller starts on its "
                "fallbacks",
                StartOutsideWarning,
                stacklevel=4,  # (simulate_system's caller: through Lockstep.step and this hook)
            )

    x, u, answers, ref_k = [plant.x.copy()], [], [], []
    while loop.running:
        (step,) = loop.step(check_start)
        answers.append(step.answer)
        ref_k.append(step.state.ref_index)
        u.append(plant.u_applied.copy())
        x.append(plant.x.copy())
        if progress is not None:
            progress(len(answers), T)
    ref_k.append(loop.plant.progress.ref_k[agent])
    return _run(S, N, seed, ctrl, plant, answers, np.array(ref_k, int), x, u, feasible_start)


def _run(S, N, seed, ctrl, plant, answers, ref_k, x, u, feasible_start) -> SystemRun:
    """The :class:`SystemRun` of the loop's answers, the reference sample of each step (and
    the last) and the plant's states and inputs."""
    T = len(answers)
    x_ref, u_ref = S.reference(ref_k)
    tight = np.full((T, S.X.A.shape[0]), np.nan)
    nominal = np.full((T, S.n), np.nan)
    for k, ans in enumerate(answers):
        hx = ans.diag.tightened_x_b
        if hx.size:
            tight[k] = S.X.b - hx
        if hasattr(ctrl, "core") and ans.diag.nominal_state.size == S.n:
            nominal[k] = ans.diag.nominal_state
    return SystemRun(
        system=S,
        horizon=N,
        seed=int(seed),
        x=np.array(x, float).reshape(T + 1, S.n),
        u=np.array(u, float).reshape(T, S.m),
        theta=plant._theta.copy(),
        x_ref=x_ref,
        u_ref=u_ref[:T],
        status=np.array([a.status for a in answers], dtype=str),
        qp_status=np.array(["" if a.diag.qp_status == "none" else a.diag.qp_status
                            for a in answers], dtype=str),  # fmt: skip
        flags=np.array([",".join(a.flags) for a in answers], dtype=str),
        step_time_s=np.array([a.step_time_s for a in answers], float),
        tightening=tight,
        feasible_start=feasible_start,
        controller=ctrl.name,
        x_nominal=nominal,
    )
