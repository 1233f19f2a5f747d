"""The plant service: the simulator(s) of a run's agents on the bus.

Publishes the state of every agent at each step and applies the command answering it: the
robot's ``State`` / ``Command`` (simulator :class:`tubempc.sim.Plant`), or any system's
``SystemState`` / ``SystemCommand`` (:class:`tubempc.systems.plant.SystemPlant`), the same
simulators as the in-process runs (:class:`tubempc.loop.spec.RunSpec`).

Clocks:

- ``lockstep``: step k waits (at most ``step_timeout_s``) for every robot's command answering
  state k; a robot whose command does not come is stopped for that step (safe stop, V = 0).
- ``realtime``: a tick every ``Ts / speed``; at each tick the command answering the last
  published state is applied if it arrived in time, otherwise the last applied set-points are
  held, and after ``watchdog_periods`` missed periods in a row (or half of a window of them:
  :class:`tubempc.loop.plant.CommandPolicy`) the robot is stopped (V = 0)
  until valid commands return.

A command is applied only if its step ``k`` is the one the plant is at and not decided yet:
duplicated, reordered or late commands are never applied (counted as ``stale``), commands for
a step not yet published are refused (``future``), payloads that fail validation are refused
(``invalid``). Every refusal is counted in :class:`PlantStats`, logged, and reported in a
``rejected`` Event (at most one per step). A robot in safe stop publishes its states with
status ``safe_stop`` until a valid command returns.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field

from tubempc import kinds
from tubempc.errors import ScenarioError
from tubempc.loop import RejectionReport
from tubempc.loop.plant import CommandPolicy, PlantSteps
from tubempc.loop.spec import RunSpec
from tubempc.scenario import Scenario
from tubempc.wire import keys
from tubempc.wire import messages as m

from . import bus
from .common import EventLog, Heartbeat, declare_ready, wait_for_services

__all__ = ["PlantOptions", "PlantStats", "main", "robot_names"]

SERVICE = "plant"
_log = logging.getLogger("tubempc.plant")
REPORT_S = 0.5
"""Shortest interval between two ``rejected`` Events / log lines [s]."""


def robot_names(n: int, prefix: str = "r", shards: int = 1) -> list[str]:
    """``["r0", "r1", ...]``: the robot ids of a fleet of ``n`` (a system's agents:
    ``prefix="a"``, ``a0, a1, ...``). With ``shards`` P > 1 the fleet is named by shard,
    robot j ``p<j mod P>r<j>``: controller i then serves exactly its shard with
    ``--fleet-prefix p<i>r`` (a prefix of the plain ids cannot split them: ``r1`` is also
    the prefix of ``r10`` … ``r19``)."""
    if not (isinstance(shards, int) and 1 <= shards <= max(n, 1)):
        raise ScenarioError(f"must be an integer in [1, {max(n, 1)}] (at most one shard a "
                            f"robot): {shards!r}", field="shards")
    if shards == 1:
        return [f"{prefix}{i}" for i in range(n)]
    return [f"p{i % shards}{prefix}{i}" for i in range(n)]


@dataclass
class PlantStats:
    """What one plant run did. ``stale_commands``: duplicated, reordered or late commands
    (their step was already decided); ``future_commands``: commands for a step the plant has
    not published (impossible from a controller: refused); ``invalid_commands``: payloads
    that failed validation; ``foreign_commands``: valid commands of another run (their ``run``
    nonce is not this run's: replayed from a recording, or from a controller of another run);
    ``other_design_commands``: valid commands of a design other than ``design_hash``, the
    run's (the design of the first command applied), each design a ``conflict`` Event;
    ``conflicting_commands``: a second command for a step that differs from the first (kept
    or applied), each a ``conflict`` Event. None of these is ever applied. ``holds``:
    robot-steps that kept the last set-points (realtime, within the watchdog);
    ``safe_stops``: robot-steps at V = 0 because no valid command came; ``paused_steps``: per
    robot, the steps its reference waited for it (:mod:`tubempc.loop.progress`: the run is that
    much longer)."""

    steps: int = 0
    states_published: int = 0
    commands_applied: int = 0
    safe_stops: int = 0
    holds: int = 0
    stale_commands: int = 0
    future_commands: int = 0
    invalid_commands: int = 0
    foreign_commands: int = 0
    other_design_commands: int = 0
    design_hash: str = ""
    conflicting_commands: int = 0
    rejected_events: int = 0
    peers_lost: int = 0
    last_rejection: str = ""
    per_robot_safe_stops: dict = field(default_factory=dict)
    paused_steps: dict = field(default_factory=dict)


class _PlantRun:
    """One run of the plant on an open session: its agents' simulators, the inbox the
    commands arrive in, the core's policy and path progress, what it publishes and counts.
    :func:`main` is the recipe that drives it."""

    def __init__(self, session, spec: RunSpec, names: list[str], steps: int, clock: str,
                 watchdog_periods: int, stats: PlantStats, plants=None):  # fmt: skip
        self.session, self.spec, self.names, self.stats = session, spec, names, stats
        self.log = EventLog(session, SERVICE)
        self.heart = Heartbeat(session, SERVICE)
        # The plant's rules, without the bus (tubempc.loop.plant.PlantSteps): this run's
        # nonce (in the RunInfo, every state, and every command answering one), the inbox the
        # commands arrive in (the callback only hands the bytes over), which command applies
        # to which step and what happens without one, each agent's place along its reference
        # (it pauses while the plant stops it: tubempc.loop.progress).
        self.steps = PlantSteps(spec, names, steps, clock, watchdog_periods, plants=plants)
        self.plants, self.run_nonce = self.steps.plants, self.steps.run
        self.inbox, self.policy = self.steps.inbox, self.steps.policy
        self.progress = self.steps.progress
        self.pubs = {r: bus.state_publisher(session, r) for r in names}
        self.rejections = RejectionReport(REPORT_S)
        self.run_info = self.steps.run_info(time.time_ns())

    def on_command(self, r: bus.Received) -> None:  # on a Zenoh thread: never raises
        try:
            self.inbox.put(r.key, r.payload, time.time_ns())
        except Exception:  # noqa: BLE001 - counted; the plant goes on
            self.inbox.invalid += 1

    def publish(self, r: str, status: str | None = None) -> None:
        """``r``'s state now (``status``: by the policy, or ``"done"``), on the bus."""
        bus.put_message(self.pubs[r], self.steps.state(r, time.time_ns(), status))

    def apply(self, k: int, active: list[str]) -> None:
        """Step ``k`` of every active agent: its command, or hold, or a safe stop."""
        decided, done = self.steps.apply(k, active)
        for r, (_cmd, d) in decided.items():
            if d.first_stop:
                self.log("safe_stop", f"{r}: no command for step {k} ({d.missed} missed)")
        for r in done:  # at the end of its path: its last state
            self.publish(r, "done")

    def _count(self) -> None:
        """The stats of what the plant's steps counted (:meth:`PlantSteps.counts`), at the
        end (the stats are read only then: no step copies every agent's counts)."""
        for name, value in self.steps.counts().items():
            setattr(self.stats, name, value)

    def report_conflicts(self) -> None:
        for design in self.inbox.take_designs():
            self.log("conflict", json.dumps({
                "design": design, "run_design": self.inbox.design,
                "what": "commands of another design than the run's: refused"}))  # fmt: skip
            _log.warning("plant: commands of design %s refused (the run's: %s)", design[:12],
                         (self.inbox.design or "")[:12])  # fmt: skip
        for r, kc in self.inbox.take_conflicts():
            self.stats.conflicting_commands += 1
            self.log("conflict", json.dumps({"robot": r, "k": kc}))
            _log.warning("plant: two different commands for %s step %d", r, kc)

    def report_rejections(self, force: bool = False) -> None:
        """A ``rejected`` Event (at most one per ``REPORT_S``) when refusals were counted; a
        log line when some were not merely stale."""
        inbox = self.inbox
        invalid, stale, future, last = inbox.counts()
        counts = (invalid, stale, future, inbox.foreign, inbox.other_design)
        if not self.rejections.update(counts, force):
            return
        was = self.rejections.previous
        new_bad = sum(counts) - sum(was) - (stale - was[1])
        self.stats.last_rejection = last
        self.stats.rejected_events += 1
        self.log("rejected", json.dumps({"invalid": invalid, "stale": stale, "future": future,
                                         "foreign": inbox.foreign,
                                         "other_design": inbox.other_design,
                                         "last": last}))  # fmt: skip
        if new_bad:
            _log.warning("plant: %d command(s) refused (%s)", new_bad, last)

    def finish(self) -> None:
        """The last states of the agents still on their way, the final counts and events."""
        stats = self.stats
        for r in self.progress.active():  # (stopped early, or out of steps: the last state)
            self.publish(r, "done")
        self._count()
        time.sleep(0.05)
        self.report_rejections(force=True)
        stats.invalid_commands, stats.stale_commands, stats.future_commands, _ = (
            self.inbox.counts()
        )
        stats.foreign_commands = self.inbox.foreign
        stats.other_design_commands = self.inbox.other_design
        stats.design_hash = self.inbox.design or ""
        self.report_conflicts()
        self.log("finished", json.dumps(stats.__dict__))


def _wait_tick(stop, heart, next_tick: float, period: float) -> float:
    """Realtime: wait for the next tick (beating meanwhile); the tick after it. A plant that
    overran by more than a period does not try to catch up."""
    next_tick += period
    if time.monotonic() - next_tick > period:
        next_tick = time.monotonic()
    while not stop.wait(min(0.25, max(0.0, next_tick - time.monotonic()))):
        heart.beat()
        if time.monotonic() >= next_tick:
            break
    return next_tick


@dataclass
class PlantOptions:
    """How :func:`main` runs the plant (each field as the ``tubempc plant`` option of the
    same name says): ``robots`` agents in ``shards`` fleets, the ``clock`` (``lockstep``:
    each step waits for every agent's command, at most ``step_timeout_s``; ``realtime``: a
    tick every ``Ts / speed``), the watchdog's periods, the services it waits for
    (``require``, at most ``wait_peers_s``), and ``max_steps`` (the run's own by default)."""

    robots: int = 1
    shards: int = 1
    clock: str = "lockstep"
    speed: float = 1.0
    step_timeout_s: float = 5.0
    watchdog_periods: int = 3
    require: tuple[str, ...] = ("controller",)
    wait_peers_s: float = 60.0
    max_steps: int | None = None


def main(conf, spec: RunSpec | Scenario, opts: PlantOptions | None = None, *,
         stop_event: threading.Event | None = None, plants=None, **options) -> PlantStats:
    """Run the plant of the agents of ``spec`` (a :class:`~tubempc.loop.spec.RunSpec`, or a
    robot scenario) on the bus; returns statistics. ``opts`` (or its fields as keywords):
    :class:`PlantOptions`. ``plants(names)``, if given, makes the agents' plants (agent →
    plant) in place of the kind's simulators: the ROS 2 bridge's robots
    (:mod:`services.ros2_bridge`).

    The recipe: open a session, subscribe to each agent's commands, serve the run's
    announcement, wait for the services it needs, announce the run, then step: publish
    each agent's state, wait for its command (or the tick), apply it, until every agent is
    done."""
    opts = opts if opts is not None else PlantOptions(**options)
    CommandPolicy([], opts.clock)  # (an unknown clock is refused before anything starts)
    spec = kinds.as_spec(spec)
    names = robot_names(opts.robots, spec.agent_prefix, opts.shards)
    steps = spec.steps if opts.max_steps is None else min(spec.steps, int(opts.max_steps))
    stats = PlantStats(per_robot_safe_stops={r: 0 for r in names})
    with bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        run = _PlantRun(session, spec, names, steps, opts.clock, opts.watchdog_periods, stats,
                        None if plants is None else plants(names))  # fmt: skip
        subs = [bus.subscribe(session, keys.cmd(r), run.on_command) for r in names]
        token = declare_ready(session, SERVICE)
        peer_lost = threading.Event()
        watcher = bus.watch_alive(
            session, None,
            lambda svc, alive: (not alive and svc.startswith("controller")) and peer_lost.set(),
            history=False,
        )  # fmt: skip
        # The run's announcement: served on request from now on (a controller started with
        # --from-run asks for it before it declares itself, one that starts again asks again),
        # and published once every peer is up (the recorder keeps it).
        announced = m.encode(run.run_info)
        subs.append(bus.serve(session, keys.RUN_INFO, lambda: announced))
        try:
            if _peers_up(session, run, opts, stop):
                bus.put_message(bus.run_info_publisher(session), run.run_info)
                run.log("started", f"{spec.agents_text(opts.robots)}, {steps} steps, "
                        f"clock {opts.clock}")  # fmt: skip
                _steps(run, opts, stop, peer_lost, stats, spec.Ts / max(opts.speed, 1e-9))
                run.finish()
        finally:
            bus.close(watcher, *subs, token)
            time.sleep(0.05)  # let the last messages leave before the session closes
    return stats


def _peers_up(session, run: _PlantRun, opts: PlantOptions, stop) -> bool:
    """Wait for the services the plant needs; False when stopped meanwhile. Raises
    ``TimeoutError`` naming the ones not seen in time."""
    missing = wait_for_services(session, opts.require, opts.wait_peers_s, stop)
    if stop.is_set():
        run.log("stopped", f"stopped by signal while waiting for {sorted(opts.require)}")
        return False
    if missing:
        run.log("error", f"peers not seen within {opts.wait_peers_s} s: {sorted(missing)}")
        raise TimeoutError(f"plant: peers not seen within {opts.wait_peers_s} s: "
                           f"{sorted(missing)}")  # fmt: skip
    return True


def _steps(run: _PlantRun, opts: PlantOptions, stop, peer_lost, stats, period: float) -> None:
    """The run's steps: each agent's state published, its command waited for (lockstep) or
    the tick (realtime), applied; conflicts, rejections and lost controllers reported."""
    inbox, progress = run.inbox, run.progress
    next_tick = time.monotonic()
    while progress.running:
        k = progress.k
        if stop.is_set():
            run.log("stopped", f"stopped by signal at step {k}")
            break
        run.heart.beat()
        inbox.begin(k)
        active = progress.active()
        for r in active:
            run.publish(r)  # ("safe_stop" while the plant stops it)
        if opts.clock == "lockstep":
            deadline = time.monotonic() + opts.step_timeout_s
            inbox.wait_all(active, k, deadline, stop, tick=run.heart.beat)
        else:
            next_tick = _wait_tick(stop, run.heart, next_tick, period)
        run.apply(k, active)
        run.report_conflicts()
        run.report_rejections()
        if peer_lost.is_set():
            stats.peers_lost += 1
            run.log("peer_lost", f"a controller went away before step {k + 1}")
            peer_lost.clear()
