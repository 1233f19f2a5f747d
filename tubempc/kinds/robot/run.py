"""One robot's run in one process: :func:`run_loop` runs a controller against a
:class:`~tubempc.kinds.robot.plant.Plant` through the loop the services run over the bus
(:class:`tubempc.loop.lockstep.Lockstep`: the plant's rules, the controller's session, the
wire's bytes between them), and :class:`SimResult` is what it gives — the run view a
recording gives of each robot too (:func:`tubempc.kinds.robot.recording.robot_run`), which
the robot's figures draw (:mod:`tubempc.kinds.robot.figures`). ``tubempc.sim`` is the public
door to these."""

from __future__ import annotations

import dataclasses
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ... import kinds
from ...controllers import make_controller
from ...controllers.base import Controller
from ...errors import TubeMPCError
from ...feasibility import StartOutsideWarning
from ...loop.lockstep import Lockstep, Record
from ...robot.design import design_for
from ...robot.metrics import RunArrays, compute_metrics
from ...scenario import Scenario
from .plant import Plant

__all__ = ["SimResult", "run_loop", "simulate"]


@dataclass(frozen=True)
class SimResult:
    """Everything recorded of one robot's run (T = number of control steps): what an
    in-process run gives, and what a recording gives of each robot
    (:func:`tubempc.kinds.robot.recording.robot_run`) — the one run view the robot's figures
    draw (:mod:`tubempc.kinds.robot.figures`).

    pose : (T+1, 3) true poses; pose_measured : (T, 3); ref_pose : (T+1, 3);
    e : (T, 3) errors seen by the controller; e_true : (T+1, 3) true errors;
    V_req, V_applied : (T, 2); slip_true, slip_measured : (T, 2); distance_m : (T,);
    status, qp_status : (T,) strings; step_time_s, qp_iterations : (T,);
    tightened_x_b : (T, r) offsets of E ⊖ R_N per step (tube controllers only, else (T, 0));
    tightened_u_b : (T, r_u) offsets of the last tightened input set;
    qp_time_s, tube_time_s : (T,) the QP's and the tube's share of each step (NaN where
    unknown); source : ``"simulation"``, or ``"recording"`` for a run read back from one —
    its ``pose`` is then the plant's published (measured) pose, and what is not on the wire
    (the true slip and errors) is NaN.
    """

    scenario: str
    controller: str
    horizon: int
    Ts: float
    t: np.ndarray
    pose: np.ndarray
    pose_measured: np.ndarray
    ref_pose: np.ndarray
    e: np.ndarray
    e_true: np.ndarray
    V_req: np.ndarray
    V_applied: np.ndarray
    u: np.ndarray
    slip_true: np.ndarray
    slip_measured: np.ndarray
    v_ref: np.ndarray
    distance_m: np.ndarray
    status: np.ndarray
    qp_status: np.ndarray
    step_time_s: np.ndarray
    qp_iterations: np.ndarray
    tightened_x_b: np.ndarray
    tightened_u_b: np.ndarray
    qp_time_s: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    tube_time_s: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    source: str = "simulation"

    def run_arrays(self) -> RunArrays:
        return RunArrays(
            controller=self.controller,
            horizon=self.horizon,
            e=self.e,
            V_req=self.V_req,
            distance_m=self.distance_m,
            status=self.status,
            qp_status=self.qp_status,
            step_time_s=self.step_time_s,
        )

    def metrics(self, scenario: Scenario) -> dict:
        m = compute_metrics(
            self.run_arrays(), e_max=scenario.E_half, v_max=scenario.robot.v_track_max
        )
        m["scenario"] = self.scenario
        return m

    def save(self, path: str | Path) -> Path:
        """Write all arrays to ``path`` (``.npz``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), np.ndarray)
        }
        meta = {
            "scenario": self.scenario,
            "controller": self.controller,
            "horizon": self.horizon,
            "Ts": self.Ts,
            "source": self.source,
        }
        np.savez_compressed(path, meta=json.dumps(meta), **arrays)
        return path


def run_loop(plant: Plant, controller: Controller, *, progress=None,
             record: Record | None = None, design_hash: str = "") -> SimResult:  # fmt: skip
    """Run ``controller`` against ``plant`` to the end of the reference, in lockstep: each
    step the plant publishes its measured state, the controller's session answers it, the
    plant applies the command its policy takes (:class:`~tubempc.loop.lockstep.Lockstep`,
    the services' rules; a command the wire refuses stops the robot, whose reference then
    waits, as over the bus). ``progress(1)`` is called after each step; ``record`` receives
    every message of the run (:func:`tubempc.loop.lockstep.recorded`: an MCAP file), whose
    commands name ``design_hash`` (the controller's design artefact's)."""
    if record is not None and (type(plant) is not Plant or plant.seed != plant.scenario.seed):
        raise TubeMPCError("a plant of its own (a study's, another seed) cannot be recorded: "
                           "the run's announcement would describe another run (its scenario)")
    spec = kinds.as_spec(plant)  # (the robot's kind: its scenario and the plant's reference)
    agent = f"{spec.agent_prefix}0"
    # (the result is the controller's own answers: no diagnostics messages needed but for
    # a record)
    loop = Lockstep(spec, {agent: plant}, {agent: controller}, steps=plant.steps,
                    diagnostics=False, record=record, design_hash=design_hash)  # fmt: skip

    def feasible_start(k: int, batch) -> None:
        if k == 0 and hasattr(controller, "feasible") and not controller.feasible(
                batch.observations[0]):  # fmt: skip
            obs = batch.observations[0]
            warnings.warn(
                f"{plant.scenario.name}: the initial pose {np.round(obs.pose, 4).tolist()} "
                f"lies outside the feasible set of the nominal MPC (N = {controller.horizon}); "
                f"the {controller.name} controller starts on its fallbacks",
                StartOutsideWarning,
                stacklevel=4,  # (run_loop's caller: through Lockstep.step and this hook)
            )

    steps, slip_true, V_applied = [], [], []
    poses, e_true = [plant.pose.copy()], [plant.true_error()]
    while loop.running:
        slip_true.append(plant.slip.at(plant.k))
        (step,) = loop.step(feasible_start)
        steps.append(step)
        poses.append(plant.pose.copy())
        e_true.append(plant.true_error())
        V_applied.append(plant.V_applied.copy())
        if progress is not None:
            progress(1)
    return _result(plant, controller, steps, loop.plant.progress.ref_k[agent], poses, e_true,
                   slip_true, V_applied)  # fmt: skip


def _result(plant, controller, steps, ref_end, poses, e_true, slip_true, V_applied):
    """The :class:`SimResult` of the loop's steps and the plant's truths."""
    T = len(steps)
    ref, s = plant.ref, plant.scenario
    last = len(ref) - 1
    j = np.array([min(st.state.ref_index, last) for st in steps], int)
    answers = [st.answer for st in steps]
    diags = [a.diag for a in answers]

    def rows(values, width):
        return np.array(values, float).reshape(T, width)

    hx = [np.asarray(d.tightened_x_b, float) for d in diags]
    hu = [np.asarray(d.tightened_u_b, float) for d in diags]
    return SimResult(
        scenario=s.name,
        controller=controller.name,
        horizon=int(controller.horizon),
        Ts=s.robot.Ts,
        t=np.array([st.state.t for st in steps], float),
        pose=np.array(poses),
        pose_measured=rows([st.state.pose for st in steps], 3),
        ref_pose=ref.pose[np.append(j, min(ref_end, last))],
        e=rows([a.e for a in answers], 3),
        e_true=np.array(e_true),
        V_req=rows([a.V for a in answers], 2),
        V_applied=rows(V_applied, 2),
        u=rows([a.u for a in answers], 2),
        slip_true=rows(slip_true, 2),
        slip_measured=rows([st.state.slip_measured for st in steps], 2),
        v_ref=np.stack([ref.v_r[j], ref.v_l[j]], axis=1).reshape(T, 2),
        distance_m=ref.distance_m[j].copy(),
        status=np.array([a.status for a in answers], dtype=str),
        qp_status=np.array([d.qp_status for d in diags], dtype=str),
        step_time_s=np.array([a.step_time_s for a in answers], float),
        qp_iterations=np.array([d.qp_iterations for d in diags], int),
        tightened_x_b=np.array(hx) if hx and hx[0].size else np.zeros((T, 0)),
        tightened_u_b=np.array(hu) if hu and hu[0].size else np.zeros((T, 0)),
        qp_time_s=np.array([d.qp_time_ms * 1e-3 for d in diags], float),
        tube_time_s=np.array([d.tube_time_ms * 1e-3 for d in diags], float),
    )


def simulate(
    scenario: Scenario,
    controller: str = "online",
    *,
    N: int | None = None,
    artefact=None,
    progress=None,
    record: Record | None = None,
    **controller_kw,
) -> SimResult:
    """Simulate ``controller`` ("online", "offline", "lf") on ``scenario`` in one process
    (``record``: every message of the run, :func:`run_loop`).

    The tube MPCs need a design artefact: computed (or loaded from the cache) when not given.
    """
    if controller != "lf" and artefact is None:
        artefact, _ = design_for(scenario)
    ctrl = make_controller(controller, scenario, artefact, N, **controller_kw)
    return run_loop(Plant(scenario), ctrl, progress=progress, record=record,
                    design_hash=artefact.content_hash if artefact is not None else "")
