"""The closed loop in one process: plant with slip, controller, reference; and its record.

:class:`Plant` is the same simulator the plant service runs behind Zenoh, so an in-process run
and a distributed lockstep run of the same scenario and seed produce the same commands.

Per step ``k = 0 .. T-2`` (``T`` reference samples):

1. the plant reports its measured pose (true pose + Gaussian noise of ``noise.state_std``) and
   measured slip (true slip + noise of ``slip.measurement_noise_std``);
2. the controller answers with the requested track set-points ``V`` (it sees the reference window
   ``k .. k+N``);
3. the plant clips ``V`` to ``[-v_max, v_max]`` and integrates the nonlinear kinematics over
   ``Ts`` with the true slip (RK4 sub-steps).
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .controllers import make_controller
from .controllers.base import Command, Controller, Observation
from .feasibility import StartOutsideWarning
from .robot.design import design_for
from .robot.error import tracking_error
from .robot.metrics import RunArrays, compute_metrics
from .robot.model import clip_tracks, plant_step
from .robot.slip import measure
from .scenario import Scenario, build_reference, build_slip

__all__ = ["Plant", "SimResult", "simulate", "run_loop"]

_NOISE_TAG = 0x5EED


class Plant:
    """The tracked robot under slip, stepped by track set-points.

    Deterministic for ``(scenario.seed, robot_index)``: the noise streams do not depend on
    the controller or on timing.
    """

    def __init__(self, scenario: Scenario, robot_index: int = 0, seed: int | None = None):
        self.scenario = scenario
        self.ref = build_reference(scenario)
        self.T = len(self.ref)
        self.slip = build_slip(scenario, self.T)
        seed = scenario.seed if seed is None else seed
        self._rng = np.random.default_rng([int(seed), int(robot_index), _NOISE_TAG])
        self.pose = np.asarray(scenario.initial_pose, float).copy()
        self.k = 0
        self.V_applied = np.zeros(2)
        self.t = 0.0

    @property
    def steps(self) -> int:
        """Number of control steps in the run."""
        return self.T - 1

    @property
    def done(self) -> bool:
        return self.k >= self.steps

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """(pose_measured (3,), slip_measured (2,)) at the current step."""
        s = self.scenario
        pose_m = self.pose + self._rng.normal(0.0, 1.0, 3) * np.asarray(s.noise.state_std)
        slip_m = measure(self.slip.at(self.k), self._rng, s.slip.measurement_noise_std)
        return pose_m, slip_m

    def observation(self, pose_m: np.ndarray, slip_m: np.ndarray, N: int) -> Observation:
        return Observation(
            k=self.k,
            t=self.k * self.scenario.robot.Ts,
            pose=pose_m,
            slip_measured=slip_m,
            ref=self.ref.window(self.k, N),
        )

    def apply(self, V: np.ndarray) -> np.ndarray:
        """Apply set-points ``V (2,)`` (clipped; non-finite → stop) over one period."""
        r = self.scenario.robot
        V = np.asarray(V, float)
        if V.shape != (2,) or not np.all(np.isfinite(V)):
            V = np.zeros(2)
        Va = clip_tracks(V, r.v_track_max)
        self.pose = plant_step(self.pose, Va, self.slip.at(self.k), r.Ts, r.b, r.substeps)
        self.V_applied = Va
        self.k += 1
        return Va

    def true_error(self) -> np.ndarray:
        return tracking_error(self.pose, self.ref.pose[min(self.k, self.T - 1)])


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


def run_loop(plant: Plant, controller: Controller, *, progress=None) -> SimResult:
    """Run ``controller`` against ``plant`` to the end of the reference."""
    T = plant.steps
    N = max(int(controller.horizon), 0)
    rec = {
        name: []
        for name in (
            "pose_m",
            "e",
            "V_req",
            "V_app",
            "u",
            "slip_t",
            "slip_m",
            "status",
            "qp",
            "time",
            "iters",
            "qp_time",
            "tube_time",
            "hx",
            "hu",
        )
    }
    poses = [plant.pose.copy()]
    e_true = [plant.true_error()]
    for k in range(T):
        pose_m, slip_m = plant.measure()
        obs = plant.observation(pose_m, slip_m, N)
        if k == 0 and hasattr(controller, "feasible") and not controller.feasible(obs):
            warnings.warn(
                f"{plant.scenario.name}: the initial pose {np.round(obs.pose, 4).tolist()} "
                f"lies outside the feasible set of the nominal MPC (N = {N}); the "
                f"{controller.name} controller starts on its fallbacks",
                StartOutsideWarning,
                stacklevel=2,
            )
        cmd: Command = controller.step(obs)
        rec["slip_t"].append(plant.slip.at(plant.k))
        V_app = plant.apply(cmd.V)
        poses.append(plant.pose.copy())
        e_true.append(plant.true_error())
        rec["pose_m"].append(pose_m)
        rec["slip_m"].append(slip_m)
        rec["e"].append(cmd.e)
        rec["V_req"].append(cmd.V)
        rec["V_app"].append(V_app)
        rec["u"].append(cmd.u)
        rec["status"].append(cmd.status)
        rec["qp"].append(cmd.diag.qp_status)
        rec["time"].append(cmd.step_time_s)
        rec["iters"].append(cmd.diag.qp_iterations)
        rec["qp_time"].append(cmd.diag.qp_time_ms * 1e-3)
        rec["tube_time"].append(cmd.diag.tube_time_ms * 1e-3)
        rec["hx"].append(np.asarray(cmd.diag.tightened_x_b, float))
        rec["hu"].append(np.asarray(cmd.diag.tightened_u_b, float))
        if progress is not None:
            progress(1)
    ref = plant.ref
    idx = np.arange(T + 1)
    s = plant.scenario
    return SimResult(
        scenario=s.name,
        controller=controller.name,
        horizon=int(controller.horizon),
        Ts=s.robot.Ts,
        t=idx[:T] * s.robot.Ts,
        pose=np.array(poses),
        pose_measured=np.array(rec["pose_m"]).reshape(T, 3),
        ref_pose=ref.pose[np.minimum(idx, len(ref) - 1)],
        e=np.array(rec["e"]).reshape(T, 3),
        e_true=np.array(e_true),
        V_req=np.array(rec["V_req"]).reshape(T, 2),
        V_applied=np.array(rec["V_app"]).reshape(T, 2),
        u=np.array(rec["u"]).reshape(T, 2),
        slip_true=np.array(rec["slip_t"]).reshape(T, 2),
        slip_measured=np.array(rec["slip_m"]).reshape(T, 2),
        v_ref=np.stack([ref.v_r[:T], ref.v_l[:T]], axis=1),
        distance_m=ref.distance_m[:T].copy(),
        status=np.array(rec["status"], dtype=str),
        qp_status=np.array(rec["qp"], dtype=str),
        step_time_s=np.array(rec["time"], float),
        qp_iterations=np.array(rec["iters"], int),
        tightened_x_b=np.array(rec["hx"]) if rec["hx"] and rec["hx"][0].size else np.zeros((T, 0)),
        tightened_u_b=np.array(rec["hu"]) if rec["hu"] and rec["hu"][0].size else np.zeros((T, 0)),
        qp_time_s=np.array(rec["qp_time"], float),
        tube_time_s=np.array(rec["tube_time"], float),
    )


def simulate(
    scenario: Scenario,
    controller: str = "online",
    *,
    N: int | None = None,
    artefact=None,
    progress=None,
    **controller_kw,
) -> SimResult:
    """Simulate ``controller`` ("online", "offline", "lf") on ``scenario`` in one process.

    The tube MPCs need a design artefact: computed (or loaded from the cache) when not given.
    """
    if controller != "lf" and artefact is None:
        artefact, _ = design_for(scenario)
    ctrl = make_controller(controller, scenario, artefact, N, **controller_kw)
    return run_loop(Plant(scenario), ctrl, progress=progress)
