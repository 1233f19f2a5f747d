"""Any LTV system of a file as a kind of run: a :class:`SystemSpec` of a
:class:`~tubempc.systems.System` (the measured ``x`` and ``theta``, the input ``u``), run by
the online tube MPC or one of its comparators (:mod:`tubempc.controllers.system`)."""

from __future__ import annotations

import numpy as np

from ... import kinds
from ...controllers.system import SYSTEM_CONTROLLERS, SystemObservation, system_controller
from ...errors import MessageError, TubeMPCError
from ...loop.spec import RunSpec
from ...ros2.plant import Ros2System
from ...ros2.robot import SimulatedSystem
from ...systems.description import System
from ...systems.file import load_system
from ...systems.plant import SystemPlant
from ...systems.portable import from_portable, to_portable
from ...systems.run import SystemRun
from ...wire import messages as m
from . import inprocess
from .figures import system_figures
from .foxglove import SystemPlots, system_layout
from .recording import system_run
from .ros2 import records as _ros2_records

__all__ = ["SystemSpec"]


@kinds.register
class SystemSpec(RunSpec):
    """Any :class:`~tubempc.systems.System`, for a run of ``steps`` steps (the system's own
    by default) with horizon ``horizon``."""

    kind = "system"
    noun = "system"
    agent_prefix = "a"
    controllers = SYSTEM_CONTROLLERS
    ros2 = True
    state_type = m.SystemState
    command_type = m.SystemCommand

    def __init__(self, system: System, *, steps: int | None = None, horizon: int | None = None,
                 seed: int = 0):  # fmt: skip
        self.system = S = system.for_run(steps, horizon)
        self.name = S.name
        self.Ts = S.Ts
        self.horizon = S.horizon
        self.steps = S.steps
        self.seed = int(seed)

    # ------------------------------------------------------------------ what it is built of
    @classmethod
    def claims(cls, doc: dict) -> bool:
        return "system" in doc

    @classmethod
    def from_description(cls, doc: dict) -> SystemSpec:
        return cls(from_portable(doc["system"]), seed=int(doc.get("seed", 0)))

    @classmethod
    def of(cls, what) -> SystemSpec | None:
        """The spec of a system, or of a :class:`~tubempc.systems.plant.SystemPlant` (its
        system and the seed of its disturbance)."""
        if isinstance(what, SystemPlant):
            return cls(what.system, seed=what.seed)
        return cls(what) if isinstance(what, System) else None

    option = "--system"

    @classmethod
    def from_options(cls, opts) -> SystemSpec:
        """``--system`` (a file, a shipped name or module:function) with its ``--steps``,
        ``--horizon`` and ``--seed`` (the disturbance's, default 0)."""
        for name in ("seed", "steps", "horizon"):
            value = getattr(opts, name, None)
            if value is not None and value < (0 if name == "seed" else 1):
                raise TubeMPCError(f"--{name} must be {'>= 0' if name == 'seed' else '>= 1'}")
        return cls(load_system(opts.system), steps=getattr(opts, "steps", None),
                   horizon=getattr(opts, "horizon", None), seed=getattr(opts, "seed", None) or 0)

    @classmethod
    def assumed(cls, opts, steps: int) -> SystemSpec:
        """For as many steps as the recording's states hold (seed 0: a plant of one's own
        draws its disturbance itself)."""
        system = load_system(opts.system)
        return cls(system.for_run(steps=steps) if steps >= 1 else system)

    inprocess = inprocess  # simulate, compare, results (its module of that name)

    @classmethod
    def option_args(cls, opts) -> list[str]:
        args = ["--system", str(opts.system)]
        if getattr(opts, "steps", None) is not None:
            args += ["--steps", str(opts.steps)]
        return args

    def describe(self) -> dict:
        return {"system": to_portable(self.system), "seed": self.seed}

    # ------------------------------------------------------------------ design, controllers
    def design_problem(self):
        return self.system.design_problem()

    def make_controller(self, controller: str, artefact):
        self.check_controller(controller)
        if artefact is None:
            raise ValueError(f"the {controller} controller of a system needs its design artefact")
        return system_controller(controller, self.system, artefact, self.horizon)

    # ------------------------------------------------------------------ the loop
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

    def observation(self, st: m.SystemState, horizon: int) -> SystemObservation:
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

    def foxglove_plots(self):
        return SystemPlots(self.system)

    def foxglove_layout(self, agents: list[str]) -> dict:
        return system_layout(self.system, agents)

    def ros2_records(self, run) -> list:
        """The run as ROS 2 messages (:mod:`tubempc.kinds.system.ros2`)."""
        return _ros2_records(self, run)

    def ros2_plant(self, mapping, agent: str, fleet: int, *, lockstep: bool = True,
                   answer_timeout_s: float = 5.0):  # fmt: skip
        """An agent of the system on ROS 2: its state and parameters in, its input out
        (``Float64MultiArray``), :class:`tubempc.ros2.plant.Ros2System`."""
        return Ros2System(mapping.system_topics(agent, fleet), self.system,
                          lockstep=lockstep, answer_timeout_s=answer_timeout_s)  # fmt: skip

    def ros2_robot(self, index: int, node, mapping, agent: str, fleet: int):
        """Agent ``index``'s simulator behind ROS 2 topics (state and parameters out, its
        input in): :class:`tubempc.ros2.robot.SimulatedSystem`."""
        return SimulatedSystem(self.make_plant(index), node, mapping.system_topics(agent, fleet))

    def make_plant(self, index: int = 0) -> SystemPlant:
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

    # ------------------------------------------------------------------ the analysis
    def recording_metrics(self, run, agent: str) -> dict:
        """The keys of ``simulate --system --json``, from the plant's record
        (:meth:`recorded_run`)."""
        return self.recorded_run(run, agent).metrics()

    def recorded_run(self, run, agent: str) -> SystemRun:
        """The plant's record of one agent as the :class:`~tubempc.systems.SystemRun` that
        ``simulate --system`` returns (:func:`tubempc.kinds.system.recording.system_run`)."""
        return system_run(run, agent)

    def figures(self, run, design=None) -> list[tuple[str, str, str, bytes]]:
        # the analysis floor draws them (heavy: matplotlib), imported when a figure is asked

        return system_figures(run, design)

    @classmethod
    def metric_rows(cls, metrics: dict) -> list[tuple[str, str]]:
        """The deviations from the reference, the violations, the solver, the step time."""

        def vec(v):
            return ", ".join(f"{x:.4g}" for x in v)

        t = metrics["step_time_ms"]
        ref = metrics.get("tracks_reference", True)
        return [
            ("system", str(metrics["system"])),
            ("controller", str(metrics.get("controller", "online"))),
            ("steps", str(metrics["steps"])),
            ("max |x − x_ref|" if ref else "max |x|", vec(metrics["max_abs_state"])),
            ("max |u − u_ref|" if ref else "max |u|", vec(metrics["max_abs_input"])),
            ("violations: state / input / any",
             "{state} / {input} / {any}".format(**metrics["constraint_violations"])),
            ("infeasible QPs", str(metrics["infeasible_steps"])),
            ("fallback steps", str(metrics["fallback_steps"])),
            ("step time median / p99 / max [ms]",
             f"{t['median']:.3f} / {t['p99']:.3f} / {t['max']:.3f}"),
        ]  # fmt: skip

    @classmethod
    def summary_lines(cls, metrics: dict[str, dict]) -> list[str]:
        """A line per agent: the system, horizon, steps, largest deviation, violations."""
        return [
            f"{'a0' if r == 'r0' else r}: {mm.get('controller', 'online')} on {mm['system']} "
            f"N={mm['horizon']} {mm['steps']} steps, "
            + ("max |x - x_ref| " if mm.get("tracks_reference", True) else "max |x| ")
            + ", ".join(f"{v:.4g}" for v in mm["max_abs_state"])
            + f", violations {mm['constraint_violations']['any']}, infeasible "
            f"{mm['infeasible_steps']}"
            for r, mm in metrics.items()
        ]
