"""What a run is about, for every floor of the loop: the robot of a scenario, or any system.

A :class:`RunSpec` answers what the controller session, the plant, the design service and the
analysis ask of a run: its messages (:class:`~tubempc.wire.messages.State` /
:class:`~tubempc.wire.messages.Command` for the robot,
:class:`~tubempc.wire.messages.SystemState` / :class:`~tubempc.wire.messages.SystemCommand` for a
system), its design problem, its controllers, the
observation a state gives, the command message of an answer, its plants, and the description a
run's announcement carries (:meth:`RunSpec.describe`, read back by :func:`spec_from_run_info`).

- :class:`RobotSpec` is the paper's tracked robot on a :class:`~tubempc.scenario.Scenario`
  (the reference over the horizon, slip, the track set-points);
- :class:`SystemSpec` is a :class:`~tubempc.systems.System` (the measured ``x`` and ``theta``,
  the input ``u``).
"""

from __future__ import annotations

import numpy as np

from ..errors import MessageError
from ..wire import messages as m

__all__ = [
    "RunSpec",
    "RobotSpec",
    "SystemSpec",
    "as_spec",
    "spec_from_description",
    "spec_from_run_info",
]


class RunSpec:
    """The interface (see the module docstring); :class:`RobotSpec` and :class:`SystemSpec`."""

    kind: str = ""
    state_type: type[m.Message]
    command_type: type[m.Message]

    name: str
    Ts: float
    horizon: int
    steps: int
    """Control steps of the run (the reference has ``steps + 1`` samples)."""

    def design_problem(self):
        raise NotImplementedError

    def make_controller(self, controller: str, artefact):
        raise NotImplementedError

    def check_state(self, st) -> None:
        """Raise :class:`MessageError` for a state this run cannot answer (beyond the
        message's own checks: the system's sizes, the reference's length)."""
        if st.ref_index > self.steps + 1:
            raise MessageError(f"reference sample {st.ref_k} beyond the run's", "ref_k")

    def observation(self, st, horizon: int):
        raise NotImplementedError

    def command(self, robot: str, seq: int, stamp_ns: int, st, answer, design_hash: str):
        raise NotImplementedError

    @staticmethod
    def input_of(cmd) -> np.ndarray:
        """The input a plant applies for a command: the robot's set-points ``V``, a
        system's ``u``."""
        return np.asarray(cmd.V if isinstance(cmd, m.Command) else cmd.u, float)

    def describe(self) -> dict:
        raise NotImplementedError


class RobotSpec(RunSpec):
    """The tracked robot of ``scenario`` (the paper's example)."""

    kind = "robot"
    state_type = m.State
    command_type = m.Command

    def __init__(self, scenario):
        from ..scenario import build_reference

        self.scenario = scenario
        self.name = scenario.name
        self.Ts = scenario.robot.Ts
        self.horizon = scenario.horizon
        self.ref = build_reference(scenario)
        self.steps = len(self.ref) - 1

    def design_problem(self):
        from ..robot.design import design_problem

        return design_problem(self.scenario)

    def make_controller(self, controller: str, artefact):
        from ..controllers import make_controller

        return make_controller(controller, self.scenario, artefact)

    def observation(self, st: m.State, horizon: int):
        from ..controllers.base import Observation

        return Observation(
            k=st.k,
            t=st.t,
            pose=st.pose,
            slip_measured=st.slip_measured,
            ref=self.ref.window(st.ref_index, horizon),
        )

    def command(self, robot, seq, stamp_ns, st, answer, design_hash) -> m.Command:
        V = np.asarray(answer.V, float)
        if not np.all(np.isfinite(V)):
            raise FloatingPointError("non-finite command")
        return m.Command(
            robot=robot,
            seq=seq,
            stamp_ns=stamp_ns,
            k=st.k,
            V=np.clip(V, -m.MAX_SET_POINT, m.MAX_SET_POINT),
            u=answer.u,
            e=answer.e,
            status=answer.status,
            step_time_ms=answer.step_time_s * 1e3,
            design_hash=design_hash,
            run=st.run,
        )

    def make_plant(self, index: int = 0):
        from ..sim import Plant

        return Plant(self.scenario, robot_index=index)

    def state_message(self, plant, robot, seq, stamp_ns, status, run, applied, ref_k) -> m.State:
        """The state the plant publishes (measured now; a ``done`` state: the last pose)."""
        if status != "done":
            pose_m, slip_m = plant.measure()
        else:
            pose_m, slip_m = plant.pose, plant.slip.at(plant.k - 1)
        return m.State(
            robot=robot,
            seq=seq,
            stamp_ns=stamp_ns,
            k=plant.k,
            t=plant.k * self.Ts,
            pose=np.asarray(pose_m, float),
            slip_measured=np.clip(slip_m, 0.0, 0.999),
            V_applied=plant.V_applied,
            status=status,
            run=run,
            applied=applied,
            ref_k=ref_k,
        )

    @staticmethod
    def held_input(plant) -> np.ndarray:
        """What a plant holds without a command: the set-points it applied last."""
        return plant.V_applied

    @staticmethod
    def safe_input(plant, ref_k: int) -> np.ndarray:
        """The input of a safe stop: the tracks at rest."""
        return np.zeros(2)

    def describe(self) -> dict:
        """The scenario's map, carrying its trajectory CSV's content (a controller or an
        analysis on another machine needs no file of the plant's)."""
        return self.scenario.self_contained().to_dict()


class SystemSpec(RunSpec):
    """Any :class:`~tubempc.systems.System`, for a run of ``steps`` steps (the system's own
    by default) with horizon ``horizon``."""

    kind = "system"
    state_type = m.SystemState
    command_type = m.SystemCommand

    def __init__(self, system, *, steps: int | None = None, horizon: int | None = None,
                 seed: int = 0):  # fmt: skip
        self.system = S = system.for_run(steps, horizon)
        self.name = S.name
        self.Ts = S.Ts
        self.horizon = S.horizon
        self.steps = S.steps
        self.seed = int(seed)

    def design_problem(self):
        return self.system.design_problem()

    def make_controller(self, controller: str, artefact):
        from ..controllers.system import SystemController

        if controller != "online":
            raise ValueError(f"a system runs the online tube MPC, not {controller!r}")
        if artefact is None:
            raise ValueError("the online tube MPC needs a design artefact")
        return SystemController(self.system, artefact, self.horizon)

    def check_state(self, st: m.SystemState) -> None:
        super().check_state(st)
        S = self.system
        if st.x.shape != (S.n,):
            raise MessageError(f"must have shape ({S.n},) for {S.name}, got {st.x.shape}", "x")
        if st.theta.shape != (S.p,):
            raise MessageError(
                f"must have shape ({S.p},) for {S.name}, got {st.theta.shape}", "theta"
            )
        if st.theta_preview.size not in (0, self.horizon * S.p):
            raise MessageError(
                f"must have {self.horizon * S.p} elements (N x p) or none, got "
                f"{st.theta_preview.size}", "theta_preview",
            )  # fmt: skip

    def observation(self, st: m.SystemState, horizon: int):
        from ..controllers.system import SystemObservation

        return SystemObservation(
            k=st.k,
            x=st.x,
            theta=st.theta,
            preview=st.theta_preview if st.theta_preview.size else None,
            ref_k=st.ref_index,
        )

    def command(self, robot, seq, stamp_ns, st, answer, design_hash) -> m.SystemCommand:
        u = np.asarray(answer.u, float)
        if not np.all(np.isfinite(u)):
            raise FloatingPointError("non-finite command")
        return m.SystemCommand(
            robot=robot,
            seq=seq,
            stamp_ns=stamp_ns,
            k=st.k,
            u=u,
            status=answer.status,
            step_time_ms=answer.step_time_s * 1e3,
            design_hash=design_hash,
            run=st.run,
        )

    def make_plant(self, index: int = 0):
        from ..systems.plant import SystemPlant

        return SystemPlant(self.system, seed=self.seed, index=index)

    def state_message(self, plant, robot, seq, stamp_ns, status, run, applied,
                      ref_k) -> m.SystemState:  # fmt: skip
        """The state the plant publishes (measured exactly)."""
        x, theta = plant.measure()
        return m.SystemState(
            robot=robot,
            seq=seq,
            stamp_ns=stamp_ns,
            k=plant.k,
            t=plant.k * self.Ts,
            x=x,
            theta=theta,
            u_applied=plant.u_applied,
            status=status,
            run=run,
            applied=applied,
            ref_k=ref_k,
        )

    @staticmethod
    def held_input(plant) -> np.ndarray:
        """What a plant holds without a command: the input it applied last (before the
        first, the safe input)."""
        return plant.u_applied if plant.u_applied.size else plant.safe_input()

    @staticmethod
    def safe_input(plant, ref_k: int) -> np.ndarray:
        """The input of a safe stop: the reference input (zero without a reference)."""
        return plant.safe_input(ref_k)

    def describe(self) -> dict:
        from ..systems.portable import to_portable

        return {"system": to_portable(self.system), "seed": self.seed}


def spec_from_description(doc: dict) -> RunSpec:
    """The spec of a run's description (:meth:`RunSpec.describe`): a system's
    ``{"system": ..., "seed": ...}``, or a robot scenario's map."""
    if not isinstance(doc, dict):
        raise MessageError(f"must be a map, got {type(doc).__name__}", field="scenario")
    if "system" in doc:
        from ..systems.portable import from_portable

        system = from_portable(doc["system"])
        return SystemSpec(system, seed=int(doc.get("seed", 0)))
    from ..scenario import scenario_from_dict

    return RobotSpec(scenario_from_dict(doc))


def spec_from_run_info(info: m.RunInfo) -> RunSpec:
    """The spec a :class:`~tubempc.wire.messages.RunInfo` announces."""
    return spec_from_description(info.scenario)


def as_spec(what) -> RunSpec:
    """A :class:`RunSpec` of a spec, a :class:`~tubempc.scenario.Scenario` or a
    :class:`~tubempc.systems.System`."""
    if isinstance(what, RunSpec):
        return what
    from ..scenario import Scenario
    from ..systems.description import System

    if isinstance(what, Scenario):
        return RobotSpec(what)
    if isinstance(what, System):
        return SystemSpec(what)
    raise TypeError(f"expected a scenario, a system or a RunSpec, got {type(what).__name__}")
