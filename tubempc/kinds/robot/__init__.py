"""The paper's tracked robot under slip as a kind of run: a :class:`RobotSpec` of a
:class:`~tubempc.scenario.Scenario` (the reference over the horizon, the measured slip, the
track set-points ``V``), with the paper's three controllers (online and offline tube MPC, the
linear feedback LF)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ... import kinds
from ...controllers import NAMES, make_controller
from ...controllers.base import Observation
from ...controllers.robot import RobotInputs
from ...errors import TubeMPCError
from ...loop.spec import RunSpec
from ...robot.design import design_problem
from ...robot.metrics import compute_metrics
from ...ros2.plant import Ros2Robot
from ...ros2.robot import SimulatedRobot
from ...scenario import Scenario, build_reference, load_scenario, scenario_from_dict
from ...wire import messages as m
from ...wire.messages import floats as _floats
from . import inprocess, recording
from .figures import robot_figures
from .foxglove import RobotScene, foxglove_layout
from .plant import Plant
from .ros2 import records as _ros2_records
from .run import SimResult

__all__ = ["RobotSpec", "SUMMARY_ROBOTS"]

SUMMARY_ROBOTS = 12
"""Up to this many robots the demo's summary has a line per robot, beyond it one fleet line."""


@kinds.register
class RobotSpec(RunSpec):
    """The tracked robot of ``scenario`` (the paper's example)."""

    kind = "robot"
    noun = "scenario"
    agent_prefix = "r"
    controllers = NAMES
    fallback = True  # a scenario's map has no marker of its own (recordings of version 1)
    ros2 = True
    state_type = m.State
    command_type = m.Command

    def __init__(self, scenario: Scenario, *, reference=None):
        self.scenario = scenario
        self.name = scenario.name
        self.Ts = scenario.robot.Ts
        self.horizon = scenario.horizon
        # (a study's plant may follow a reference of its own: in process only, it is not
        # what the scenario's description says)
        self.ref = build_reference(scenario) if reference is None else reference
        self.steps = len(self.ref) - 1

    # ------------------------------------------------------------------ what it is built of
    @classmethod
    def claims(cls, doc: dict) -> bool:
        return True  # the fallback: any description no other kind claims is a scenario's

    @classmethod
    def from_description(cls, doc: dict) -> RobotSpec:
        return cls(scenario_from_dict(doc))

    @classmethod
    def of(cls, what) -> RobotSpec | None:
        """The spec of a scenario, or of a :class:`~tubempc.kinds.robot.plant.Plant` (its
        scenario and the reference it follows)."""
        if isinstance(what, Plant):
            return cls(what.scenario, reference=what.ref)
        return cls(what) if isinstance(what, Scenario) else None

    option = "--scenario"

    @classmethod
    def chosen_by(cls, opts) -> bool:
        # (the scenario has a default: chosen when given, and the fallback when no kind is)
        return bool(getattr(opts, "scenario_given", False))

    @classmethod
    def from_options(cls, opts) -> RobotSpec:
        """``--scenario`` (a shipped name or a TOML file) with its ``--seed`` and
        ``--horizon``."""
        if getattr(opts, "steps", None) is not None:
            raise TubeMPCError("--steps is an option of --system runs (a scenario has its own "
                               "length)")  # fmt: skip
        s = load_scenario(opts.scenario)
        if getattr(opts, "seed", None) is not None:
            s = dataclasses.replace(s, seed=int(opts.seed))
        if getattr(opts, "horizon", None) is not None:
            s = dataclasses.replace(s, controller=dataclasses.replace(s.controller,
                                                                      N=opts.horizon))  # fmt: skip
        return cls(s)

    inprocess = inprocess  # simulate, compare, results (its module of that name)

    @classmethod
    def option_args(cls, opts) -> list[str]:
        return ["--scenario", str(opts.scenario)]

    def describe(self) -> dict:
        """The scenario's map, carrying its trajectory CSV's content (a controller or an
        analysis on another machine needs no file of the plant's)."""
        return self.scenario.self_contained().to_dict()

    # ------------------------------------------------------------------ design, controllers
    def design_problem(self):
        return design_problem(self.scenario)

    def needs_design(self, controller: str) -> bool:
        return controller != "lf"

    def make_controller(self, controller: str, artefact):
        return make_controller(controller, self.scenario, artefact)

    # ------------------------------------------------------------------ the loop
    def observation(self, st: m.State, horizon: int) -> Observation:
        return Observation(
            k=st.k,
            t=st.t,
            pose=st.pose,
            slip_measured=st.slip_measured,
            ref=self.ref.window(st.ref_index, horizon),
        )

    def inputs(self, states: list, horizon: int) -> RobotInputs:
        """The states' columns, their reference windows one fancy index into the reference
        (the samples ``Reference.window`` gives)."""
        ref = self.ref
        ref_i = np.array([st.ref_index for st in states], dtype=int).reshape(-1, 1)
        idx = np.minimum(ref_i + np.arange(horizon + 1), len(ref) - 1)
        return RobotInputs(
            ks=[st.k for st in states],
            ts=[st.t for st in states],
            poses=np.array([st.pose for st in states], float).reshape(-1, 3),
            slips=np.array([st.slip_measured for st in states], float).reshape(-1, 2),
            ref_pose=ref.pose[idx],
            ref_v_r=ref.v_r[idx],
            ref_v_l=ref.v_l[idx],
        )

    def command(self, robot, seq, stamp_ns, st, answer, design_hash) -> m.Command:
        # (plain floats: a fleet's burst builds one per robot, numpy per element costs more)
        V = _floats(answer.V)
        if not all(map(math.isfinite, V)):
            raise FloatingPointError("non-finite command")
        lim = m.MAX_SET_POINT
        return m.Command(
            robot=robot,
            seq=seq,
            stamp_ns=stamp_ns,
            k=st.k,
            V=[min(max(v, -lim), lim) for v in V],
            u=_floats(answer.u),
            e=_floats(answer.e),
            status=answer.status,
            step_time_ms=answer.step_time_s * 1e3,
            design_hash=design_hash,
            run=st.run,
        )

    def compare(self, again: m.Command, recorded: m.Command, answer) -> dict[str, float]:
        """The rerun's command against the recorded one: ``V``, ``u`` and ``e``."""
        return {
            "V": float(np.max(np.abs(again.V - recorded.V))),
            "u": float(np.max(np.abs(np.asarray(answer.u, float) - recorded.u))),
            "e": float(np.max(np.abs(np.asarray(answer.e, float) - recorded.e))),
        }

    def foxglove_plots(self) -> RobotScene:
        """The robot's 3-D scene and the bounds beside its plots
        (:mod:`tubempc.kinds.robot.foxglove`)."""
        return RobotScene(self.scenario)

    @classmethod
    def unannounced_plots(cls) -> RobotScene:
        """Without the scenario: the bounds each Diagnostics carries (no scene)."""
        return RobotScene(None)

    def foxglove_layout(self, agents: list[str]) -> dict:
        return foxglove_layout(agents[0] if agents else "r0")

    def make_plant(self, index: int = 0) -> Plant:
        return Plant(self.scenario, robot_index=index)

    def ros2_plant(self, mapping, agent: str, fleet: int, *, lockstep: bool = True,
                   answer_timeout_s: float = 5.0):  # fmt: skip
        """A tracked robot on ROS 2: odometry in, its twist out (the scenario's track
        width converts the set-points), :class:`tubempc.ros2.plant.Ros2Robot`."""
        return Ros2Robot(mapping.topics(agent, fleet), self.scenario.robot.b,
                         lockstep=lockstep, answer_timeout_s=answer_timeout_s)  # fmt: skip

    def ros2_robot(self, index: int, node, mapping, agent: str, fleet: int):
        """The simulator of robot ``index`` behind ROS 2 topics (odometry and slip out, its
        twist in): :class:`tubempc.ros2.robot.SimulatedRobot`."""
        return SimulatedRobot(self.make_plant(index), self.scenario.robot.b, node,
                              mapping.topics(agent, fleet))  # fmt: skip

    def ros2_demo_mapping(self, agents: list[str]) -> dict:
        """Each robot's odometry, slip and command topics (``/odom``, ``/slip``, ``/cmd_vel``
        for one robot; under ``/<robot>/`` for a fleet): a simulated robot publishes its slip."""
        def ns(r: str) -> str:
            return "" if len(agents) == 1 else f"/{r}"

        return {"robots": {r: {"odom": f"{ns(r)}/odom", "cmd_vel": f"{ns(r)}/cmd_vel",
                               "slip": f"{ns(r)}/slip"} for r in agents}}  # fmt: skip

    def ros2_records(self, run) -> list:
        """The run as ROS 2 messages (:mod:`tubempc.kinds.robot.ros2`)."""
        return _ros2_records(self, run)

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

    # ------------------------------------------------------------------ the analysis
    def recording_metrics(self, run, agent: str) -> dict:
        """The keys of ``simulate --json``, from the plant's record (the arrays of
        :meth:`recorded_run`; of a recording without it, the commands' own account:
        :func:`tubempc.kinds.robot.recording.run_arrays`)."""
        met = compute_metrics(
            self.metric_arrays(run, agent), e_max=self.scenario.E_half,
            v_max=self.scenario.robot.v_track_max,
        )  # fmt: skip
        met["scenario"] = self.name
        return met

    @staticmethod
    def metric_arrays(run, agent: str):
        """The metrics' arrays of one robot of ``run`` (a
        :class:`~tubempc.robot.metrics.RunArrays`): the plant's record, or the commands' own
        account of a recording without it (:func:`tubempc.kinds.robot.recording.run_arrays`;
        what the deprecated ``RunLog.run_arrays`` returns)."""
        return recording.run_arrays(run, agent)

    def recorded_run(self, run, agent: str) -> SimResult:
        """One robot's run from the plant's record as a :class:`~tubempc.sim.SimResult`,
        what ``simulate`` returns (:func:`tubempc.kinds.robot.recording.robot_run`: the view
        the robot's figures draw; its ``run_arrays()`` what the metrics count)."""
        return recording.robot_run(run, agent)

    def agreement(self, run, agent: str) -> dict | None:
        """The controller's tracking errors against the plant's states
        (:func:`tubempc.kinds.robot.recording.agreement`)."""
        return recording.agreement(run, agent)

    @classmethod
    def unannounced_figures(cls, run) -> list[tuple[str, str, str, bytes]]:
        return robot_figures(run)  # (each one that cannot be drawn: a note)

    def figures(self, run, design=None) -> list[tuple[str, str, str, bytes]]:
        # the analysis floor draws them (heavy: matplotlib), imported when a figure is asked

        return robot_figures(run)

    def agents_text(self, n: int) -> str:
        return f"{n} robot(s)"

    @classmethod
    def metric_rows(cls, metrics: dict) -> list[tuple[str, str]]:
        """The errors against the reference, the violations, the solver, the step time."""
        mx, rms = metrics["max_abs_error"], metrics["rms_error"]
        t = metrics["step_time_ms"]
        return [
            ("steps", str(metrics["steps"])),
            ("distance [m]", f"{metrics['distance_m']:.2f}"),
            ("max |e_x| [m]", f"{mx['longitudinal_m']:.4f}"),
            ("max |e_y| [m]", f"{mx['lateral_m']:.4f}"),
            ("max |e_θ| [deg]", f"{mx['orientation_deg']:.3f}"),
            ("rms e_x [m]", f"{rms['longitudinal_m']:.4f}"),
            ("rms e_y [m]", f"{rms['lateral_m']:.4f}"),
            ("rms e_θ [deg]", f"{rms['orientation_deg']:.3f}"),
            ("violations: state / track / any",
             "{state} / {track_velocity} / {any}".format(**metrics["constraint_violations"])),
            ("infeasible QPs", str(metrics["infeasible_steps"])),
            ("fallback steps", str(metrics["fallback_steps"])),
            ("step time median / p99 / max [ms]",
             f"{t['median']:.3f} / {t['p99']:.3f} / {t['max']:.3f}"),
        ]  # fmt: skip

    @classmethod
    def summary_lines(cls, metrics: dict[str, dict]) -> list[str]:
        """A line per robot, or beyond :data:`SUMMARY_ROBOTS` one fleet line with the robot
        of each worst error."""
        if len(metrics) > SUMMARY_ROBOTS:
            ms = list(metrics.values())
            worst = []
            for key, fmt, unit in (("longitudinal_m", ".4f", " m"), ("lateral_m", ".4f", " m"),
                                   ("orientation_deg", ".3f", "°")):  # fmt: skip
                r = max(metrics, key=lambda q, key=key: metrics[q]["max_abs_error"][key])
                worst.append(f"{metrics[r]['max_abs_error'][key]:{fmt}}{unit} ({r})")
            return [
                f"{len(metrics)} robots: {ms[0]['controller']} N={ms[0]['horizon']}, "
                f"{sum(m['steps'] for m in ms)} steps, max |e| {' '.join(worst)}, violations "
                f"{sum(m['constraint_violations']['any'] for m in ms)}, infeasible "
                f"{sum(m['infeasible_steps'] for m in ms)} (per robot: metrics.json)"
            ]
        lines = []
        for r, mm in metrics.items():
            mx = mm["max_abs_error"]
            lines.append(
                f"{r}: {mm['controller']} N={mm['horizon']} {mm['steps']} steps, max |e| "
                f"{mx['longitudinal_m']:.4f} m {mx['lateral_m']:.4f} m "
                f"{mx['orientation_deg']:.3f}°, violations "
                f"{mm['constraint_violations']['any']}, infeasible {mm['infeasible_steps']}"
            )
        return lines
