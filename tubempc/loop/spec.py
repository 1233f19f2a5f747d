"""What a run is about, for every floor of the loop: the protocol of a kind of run.

A :class:`RunSpec` answers what the controller session, the plant, the design service, replay
and the analysis ask of a run: its messages (a state type and a command type of
:mod:`tubempc.wire.messages`), its design problem, its controllers, the observation a state
gives, the command message of an answer, its plants, the description a run's announcement
carries (:meth:`RunSpec.describe`, read back by :func:`tubempc.kinds.from_description`), and
how a rerun's command compares with a recorded one.

The kinds are plug-ins (:mod:`tubempc.kinds`): the paper's robot
(:class:`tubempc.kinds.robot.RobotSpec`) and any LTV system
(:class:`tubempc.kinds.system.SystemSpec`) are two of them, each a package that subclasses
:class:`RunSpec` and registers itself; nothing outside a kind's package branches on the kind.
"""

from __future__ import annotations

import numpy as np

from .._moved import moved_names
from ..artefact import cached_design
from ..errors import MessageError, ScenarioError
from ..wire import messages as m

__all__ = ["RunSpec"]


class RunSpec:
    """The protocol of a kind of run (see the module docstring).

    Class attributes a kind sets: ``kind`` (its registry name), ``noun`` (what a run of it is
    about, in messages: "scenario", "system"), ``agent_prefix`` (the ids of a fleet's agents:
    ``r0, r1, ...``), ``controllers`` (the controllers it can run, the first the default),
    ``state_type`` / ``command_type`` (its wire messages), ``fallback`` (it claims the
    descriptions no other kind claims, and runs when the options choose no kind), ``option``
    (the command-line option that chooses it), ``ros2`` (its agents can be ROS 2 robots). An
    instance knows ``name``, ``Ts``, ``horizon`` and ``steps``.
    """

    kind: str = ""
    noun: str = "run"
    agent_prefix: str = "a"
    controllers: tuple[str, ...] = ("online",)
    fallback: bool = False
    ros2: bool = False
    """Its agents can be ROS 2 robots (:meth:`ros2_plant`, :meth:`ros2_robot`)."""
    state_type: type[m.Message]
    command_type: type[m.Message]

    name: str
    Ts: float
    horizon: int
    steps: int
    """Control steps of the run (the reference has ``steps + 1`` samples)."""

    # ------------------------------------------------------------------ what it is built of
    @classmethod
    def claims(cls, doc: dict) -> bool:
        """Is ``doc`` (a run's description) this kind's? By default: its ``kind`` key."""
        return doc.get("kind") == cls.kind

    @classmethod
    def from_description(cls, doc: dict) -> RunSpec:
        """The spec of a description this kind claims."""
        raise NotImplementedError

    @classmethod
    def of(cls, what) -> RunSpec | None:
        """The spec of an object this kind is built from (a scenario, a system), else None."""
        return None

    # ------------------------------------------------------------------ chosen by options
    option: str = ""
    """The command-line option that chooses this kind (``--system`` a system's); empty: a
    run of this kind is given by its description (``--run FILE``), or it is the fallback."""

    @classmethod
    def chosen_by(cls, opts) -> bool:
        """Do the options ``opts`` (an argparse namespace or the demo's options) choose this
        kind? By default: its :attr:`option` given."""
        return bool(cls.option) and bool(getattr(opts, cls.option.lstrip("-"), None))

    @classmethod
    def from_options(cls, opts) -> RunSpec:
        """The run the options say, of this kind (its own options, ``--seed``,
        ``--horizon``); raises :class:`~tubempc.errors.TubeMPCError` naming a wrong one."""
        raise ScenarioError(f"a {cls.noun}'s run is given by its description (--run FILE)")

    # ------------------------------------------------------------------ in one process
    inprocess = None
    """The module of the kind's in-process commands (``simulate``, ``simulation_text``,
    ``comparison``, ``write_results``: what the methods below call), or None (refused)."""

    @classmethod
    def _inprocess(cls, command: str):
        if cls.inprocess is None:
            raise ScenarioError(f"{command} runs no {cls.noun}'s run in process")
        return cls.inprocess

    @classmethod
    def simulate(cls, opts, bar) -> tuple[dict, list[str]]:
        """``tubempc simulate``: the run the options say, in one process: its metrics (what
        ``--json`` prints) and warnings. ``bar(total, desc)``: a progress bar."""
        return cls._inprocess("simulate").simulate(opts, bar)

    @classmethod
    def simulation_text(cls, metrics: dict) -> str:
        """:meth:`simulate`'s metrics for a person."""
        return cls._inprocess("simulate").simulation_text(metrics)

    @classmethod
    def comparison(cls, opts, quiet: bool) -> tuple[dict, str]:
        """``tubempc compare``: the online tube MPC beside its comparators: the result and
        its table."""
        return cls._inprocess("compare").compare(opts, quiet)

    @classmethod
    def write_results(cls, opts, quick: bool) -> str:
        """``tubempc results``: the results page of this kind; the directory written."""
        return cls._inprocess("results").write_results(opts, quick)

    @classmethod
    def assumed(cls, opts, steps: int) -> RunSpec:
        """The run the options say, for a recording without its announcement whose states
        reach step ``steps`` (``analyze --system FILE``): by default :meth:`from_options`."""
        return cls.from_options(opts)

    @classmethod
    def option_args(cls, opts) -> list[str]:
        """The options that say this kind's run, as every service's command line takes them
        (what the demo passes on to each)."""
        return []

    def describe(self) -> dict:
        """The run's description, JSON-able (``RunInfo.scenario``): all another process
        needs to know the run."""
        raise NotImplementedError

    # ------------------------------------------------------------------ design, controllers
    def design_problem(self):
        raise NotImplementedError

    def design(self, cache_dir=None):
        """``(artefact, from_cache)``: the run's design, cached by its problem's hash."""
        return cached_design(self.design_problem(), cache_dir)

    def needs_design(self, controller: str) -> bool:
        """Does ``controller`` need the design artefact?"""
        return True

    def check_controller(self, controller: str) -> None:
        """Raise ``ValueError`` for a controller this kind does not run."""
        if controller not in self.controllers:
            raise ValueError(
                f"a {self.noun} runs {' or '.join(self.controllers)}, not {controller!r}"
            )

    def make_controller(self, controller: str, artefact):
        raise NotImplementedError

    # ------------------------------------------------------------------ the loop
    def check_state(self, st) -> None:
        """Raise :class:`MessageError` for a state this run cannot answer (beyond the
        message's own checks: the system's sizes, the reference's length)."""
        if st.ref_index > self.steps + 1:
            raise MessageError(f"reference sample {st.ref_k} beyond the run's", "ref_k")

    def observation(self, st, horizon: int):
        """What a controller of ``horizon`` steps sees of the state ``st``."""
        raise NotImplementedError

    def inputs(self, states: list, horizon: int):
        """The batch form of ``states`` (what a batching controller's ``inputs_of`` gives of
        their observations, :mod:`tubempc.controllers.fleet`), built straight from the
        states; ``None`` (the default): built from the observations when a batch asks."""
        return None

    def command(self, robot: str, seq: int, stamp_ns: int, st, answer, design_hash: str):
        raise NotImplementedError

    @staticmethod
    def input_of(cmd) -> np.ndarray:
        """The input a plant applies for a command (its message's ``input``: the robot's
        set-points ``V``, a system's ``u``)."""
        return np.asarray(cmd.input, float)

    def compare(self, again, recorded, answer) -> dict[str, float]:
        """How far a rerun's command (``again``, from the controller's ``answer``) is from the
        recorded one: the largest absolute difference per quantity (``replay --check``).
        By default the input; inputs of different sizes differ infinitely."""
        a, b = self.input_of(again), self.input_of(recorded)
        return {"u": float(np.max(np.abs(a - b))) if a.shape == b.shape else float("inf")}

    def make_plant(self, index: int = 0):
        raise NotImplementedError

    def foxglove_plots(self):
        """What the run draws in Foxglove of its own, beside the JSON of its messages and the
        event log: an object of the :class:`tubempc.analysis.scene.FoxglovePlots` protocol
        (the robot's 3-D scene, a system's named plots), or None (the default: nothing more).
        A new one per call: it keeps the state of one stream of messages."""
        return None

    @classmethod
    def unannounced_plots(cls):
        """What the fallback kind draws of a recording that does not say what it ran (as
        :meth:`foxglove_plots`, from the messages alone), or None (the default)."""
        return None

    def foxglove_layout(self, agents: list[str]) -> dict | None:
        """A Foxglove layout for the run's ``agents``, or None (the default)."""
        return None

    def ros2_plant(self, mapping, agent: str, fleet: int, *, lockstep: bool = True,
                   answer_timeout_s: float = 5.0):  # fmt: skip
        """The plant of ``agent`` (of a run of ``fleet`` agents) when it is on ROS 2: a
        :class:`tubempc.ros2.plant.Ros2Plant` whose topics the ``mapping``
        (:class:`~tubempc.ros2.plant.Mapping`) gives, what ``tubempc ros2-bridge`` steps in
        place of :meth:`make_plant`'s simulator. By default a kind has none (refused)."""
        raise ScenarioError(f"a {self.noun}'s run has no ROS 2 mapping")

    def ros2_robot(self, index: int, node, mapping, agent: str, fleet: int):
        """Agent ``index``'s simulator as a ROS 2 participant (:mod:`tubempc.ros2.robot`: what
        ``tubempc ros2-robot`` serves), its entities on ``node``, its topics the
        ``mapping``'s. By default a kind has none (refused)."""
        raise ScenarioError(f"a {self.noun}'s run has no simulated ROS 2 robot")

    def ros2_demo_mapping(self, agents: list[str]) -> dict:
        """The mapping (its tables, :func:`tubempc.ros2.plant.read_mapping`) that the demo's
        simulated agents and its bridge share (``demo --ros2``); by default none (the
        defaults)."""
        return {}

    def ros2_records(self, run) -> list:
        """The run's recording (``run``: a :class:`tubempc.analysis.load.RunLog`) as ROS 2
        messages, :class:`tubempc.ros2.bag.Ros2Record` (``export --format ros2``). By default
        a kind has none (refused with a message)."""
        raise ScenarioError(f"a {self.noun}'s run has no ROS 2 export")

    # ------------------------------------------------------------------ the analysis
    def recording_metrics(self, run, agent: str) -> dict:
        """The metrics of one agent of a recorded run (``run``: a
        :class:`tubempc.analysis.load.RunLog`), from the plant's own record."""
        raise NotImplementedError

    def recorded_run(self, run, agent: str):
        """One agent's run from the plant's record in ``run`` (a
        :class:`tubempc.analysis.load.RunLog`), as the kind's in-process run gives it: what
        its metrics and figures are computed from either way."""
        raise NotImplementedError(f"a {self.noun}'s run has no recorded-run view")

    def agreement(self, run, agent: str) -> dict | None:
        """Whether the controller's own account of each step agrees with the plant's states
        in ``run`` (``{"checked", "disagree", "max_diff", "first_k"}``), or ``None``: nothing
        to compare (the default)."""
        return None

    @classmethod
    def unannounced_figures(cls, run) -> list[tuple[str, str, str, bytes]]:
        """The figures of a recording that does not say what it ran, as the fallback kind
        draws them (those it cannot draw replaced by a note); none by default."""
        return []

    def figures(self, run, design=None) -> list[tuple[str, str, str, bytes]]:
        """The report's figures of a recorded run: ``(stem, title, caption, PNG bytes)``
        each (``design``: the run's artefact, if at hand). None by default."""
        return []

    def agents_text(self, n: int) -> str:
        """How a log line names ``n`` agents of this run."""
        return f"{n} agent(s) of {self.name}"

    @classmethod
    def metric_rows(cls, metrics: dict) -> list[tuple[str, str]]:
        """The report's table of one agent's metrics: ``(label, value)`` rows. By default
        every number, and every number of a nested map as ``outer.inner``."""
        rows = []
        for key, value in metrics.items():
            items = value.items() if isinstance(value, dict) else [("", value)]
            for sub, v in items:
                if isinstance(v, (bool, int, float, str)):
                    label = f"{key}.{sub}" if sub else key
                    rows.append((label, f"{v:.4g}" if isinstance(v, float) else str(v)))
        return rows

    @classmethod
    def summary_lines(cls, metrics: dict[str, dict]) -> list[str]:
        """The demo's summary of each agent's metrics (:meth:`recording_metrics`); by
        default its steps and, where the metrics have them, violations and infeasible steps."""
        out = []
        for agent, mm in metrics.items():
            parts = [f"{agent}: {mm.get('steps', '?')} steps"]
            if isinstance(mm.get("constraint_violations"), dict):
                parts.append(f"violations {mm['constraint_violations'].get('any', '?')}")
            if "infeasible_steps" in mm:
                parts.append(f"infeasible {mm['infeasible_steps']}")
            out.append(", ".join(parts))
        return out


_MOVED = {
    "RobotSpec": "tubempc.kinds.robot",
    "SystemSpec": "tubempc.kinds.system",
    "as_spec": "tubempc.kinds",
    "spec_from_description": ("tubempc.kinds", "from_description"),
    "spec_from_run_info": ("tubempc.kinds", "from_run_info"),
}


__getattr__ = moved_names(__name__, _MOVED)  # (the names that moved to tubempc.kinds)
