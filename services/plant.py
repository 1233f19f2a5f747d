"""The plant service: the robot simulator(s) on the bus.

Publishes ``State`` of every robot at each step and applies the ``Command`` answering it.
The simulator is :class:`tubempc.sim.Plant`, the same as the in-process simulation.

Clocks:

- ``lockstep``: step k waits (at most ``step_timeout_s``) for every robot's command answering
  state k; a robot whose command does not come is stopped for that step (safe stop, V = 0).
- ``realtime``: a tick every ``Ts / speed``; at each tick the command answering the last
  published state is applied if it arrived in time, otherwise the last applied set-points are
  held, and after ``watchdog_periods`` missed periods in a row the robot is stopped (V = 0)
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
import secrets
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from tubempc import keys
from tubempc import messages as m
from tubempc.progress import PathProgress
from tubempc.scenario import Scenario
from tubempc.sim import Plant

from . import bus
from .common import EventLog, Heartbeat, wait_for_services

__all__ = ["PlantStats", "main", "robot_names"]

SERVICE = "plant"
_log = logging.getLogger("tubempc.plant")
REPORT_S = 0.5
"""Shortest interval between two ``rejected`` Events / log lines [s]."""


def robot_names(n: int, prefix: str = "r") -> list[str]:
    """``["r0", "r1", ...]``: the robot ids of a fleet of ``n``."""
    return [f"{prefix}{i}" for i in range(n)]


@dataclass
class PlantStats:
    """What one plant run did. ``stale_commands``: duplicated, reordered or late commands
    (their step was already decided); ``future_commands``: commands for a step the plant has
    not published (impossible from a controller: refused); ``invalid_commands``: payloads
    that failed validation; ``foreign_commands``: valid commands of another run (their ``run``
    nonce is not this run's: replayed from a recording, or from a controller of another run);
    ``conflicting_commands``: a second command for a step that differs from the first (kept
    or applied), each a ``conflict`` Event. None of these is ever applied. ``holds``:
    robot-steps that kept the last set-points (realtime, within the watchdog);
    ``safe_stops``: robot-steps at V = 0 because no valid command came; ``paused_steps``: per
    robot, the steps its reference waited for it (:mod:`tubempc.progress`: the run is that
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
    conflicting_commands: int = 0
    rejected_events: int = 0
    peers_lost: int = 0
    last_rejection: str = ""
    per_robot_safe_stops: dict = field(default_factory=dict)
    paused_steps: dict = field(default_factory=dict)


class _Inbox:
    """Zenoh callback target: per robot, the one valid command answering the step the plant
    is at (validated here: cheap). Everything else is counted and dropped on arrival:

    - invalid: not a ``Command`` for this key's robot (bad bytes, types, NaN, schema ...);
    - stale: its step is already decided (a duplicate, a reordered or a late command);
    - future: its step has not been published yet (no controller can answer it).
    """

    def __init__(self, robots: list[str], run: str = ""):
        self._lock = threading.Lock()
        self.run = run  # this run's nonce: a command of any other run is refused (foreign)
        self.foreign = 0
        self.conflicts: list[tuple[str, int]] = []  # (robot, k): two different commands
        self._taken: dict[str, tuple[int, str]] = {}  # robot -> (k, digest) decided last
        self.arrived = threading.Condition(self._lock)
        self._robots = set(robots)
        self._cmd: dict[str, m.Command] = {}
        self._step = 0
        self._closed: dict[str, int] = {r: -1 for r in robots}
        self.invalid = 0
        self.stale = 0
        self.future = 0
        self.last_error = ""

    def __call__(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            robot = keys.robot_of(key)
            cmd = m.decode(bytes(sample.payload), m.Command)
            if cmd.robot != robot or robot not in self._robots:
                raise m.MessageError("robot id does not match the key", field="robot")
        except Exception as e:  # noqa: BLE001 - a Zenoh callback must never raise
            with self._lock:
                self.invalid += 1
                self.last_error = f"{key[:100]}: {e}"[:500]
            return
        with self.arrived:
            if cmd.run != self.run:
                self.foreign += 1
                self.last_error = f"{key}: command of run {cmd.run[:20]!r}, not this run's"
                return
            if cmd.k <= self._closed[robot]:
                self.stale += 1
                taken = self._taken.get(robot)
                if taken is not None and taken[0] == cmd.k and taken[1] != m.command_digest(cmd):
                    self.conflicts.append((robot, cmd.k))
            elif cmd.k > self._step:
                self.future += 1
                self.last_error = f"{key}: command for step {cmd.k}, plant at {self._step}"
            elif robot in self._cmd:
                self.stale += 1  # a duplicate of the command already waiting: keep the first
                if m.command_digest(self._cmd[robot]) != m.command_digest(cmd):
                    self.conflicts.append((robot, cmd.k))
            else:
                self._cmd[robot] = cmd
                self.arrived.notify_all()

    def begin(self, k: int) -> None:
        """The plant is about to publish the states of step ``k``."""
        with self._lock:
            self._step = k

    def take(self, robot: str, k: int) -> m.Command | None:
        """Decide step ``k`` of ``robot``: its command, or ``None``; later ones are stale."""
        with self._lock:
            self._closed[robot] = k
            cmd = self._cmd.pop(robot, None)
            cmd = cmd if cmd is not None and cmd.k == k else None
            if cmd is not None:
                self._taken[robot] = (k, m.command_digest(cmd))
            return cmd

    def take_conflicts(self) -> list[tuple[str, int]]:
        """The ``(robot, k)`` of the conflicts since the last call."""
        with self._lock:
            out, self.conflicts = self.conflicts, []
            return out

    def wait_all(
        self,
        robots: list[str],
        k: int,
        deadline: float,
        stop: threading.Event | None = None,
        poll_s: float = 0.05,
        tick=None,
    ) -> None:
        """Wait until every robot's command is in, ``deadline`` passes or ``stop`` is set;
        ``tick()`` (the heartbeat) is called every ``poll_s`` meanwhile, outside the lock."""
        while True:
            with self.arrived:
                if all(r in self._cmd for r in robots):
                    return
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return
                self.arrived.wait(min(left, poll_s) if (stop or tick) else left)
            if tick is not None:
                tick()

    def counts(self) -> tuple[int, int, int, str]:
        with self._lock:
            return self.invalid, self.stale, self.future, self.last_error


def main(
    conf,
    scenario: Scenario,
    *,
    robots: int = 1,
    clock: str = "lockstep",
    speed: float = 1.0,
    step_timeout_s: float = 5.0,
    watchdog_periods: int = 3,
    require: tuple[str, ...] = ("controller",),
    wait_peers_s: float = 60.0,
    max_steps: int | None = None,
    stop_event: threading.Event | None = None,
) -> PlantStats:
    """Run the plant of ``robots`` robots through ``scenario`` on the bus; returns statistics."""
    if clock not in ("lockstep", "realtime"):
        raise ValueError(f"clock must be lockstep or realtime, not {clock!r}")
    names = robot_names(robots)
    plants = {r: Plant(scenario, robot_index=i) for i, r in enumerate(names)}
    steps = min(p.steps for p in plants.values())
    if max_steps is not None:
        steps = min(steps, int(max_steps))
    stats = PlantStats(per_robot_safe_stops={r: 0 for r in names})
    Ts = scenario.robot.Ts
    with bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        log = EventLog(session, SERVICE)
        # This run's nonce: in the RunInfo, every State, and every Command answering one (so
        # that a recording, and the plant, tell this run's commands from any other's).
        run_nonce = secrets.token_hex(8)
        inbox = _Inbox(names, run_nonce)
        subs = [session.declare_subscriber(keys.cmd(r), inbox) for r in names]
        pubs = {r: bus.state_publisher(session, r) for r in names}
        token = bus.declare_alive(session, SERVICE)
        heart = Heartbeat(session, SERVICE)
        peer_lost = threading.Event()
        watcher = bus.watch_alive(
            session,
            None,
            lambda svc, alive: (not alive and svc.startswith("controller")) and peer_lost.set(),
            history=False,
        )
        seqs = {r: 0 for r in names}
        # Each robot's place along its reference: it pauses while the plant stops the robot,
        # and the run lasts until every robot reached its end (tubempc.progress).
        progress = PathProgress(names, steps)
        applied = {r: "" for r in names}  # digest of the command applied in the last step

        def publish(r: str, status: str = "ok") -> None:
            p = plants[r]
            pose_m, slip_m = p.measure() if status != "done" else (p.pose, p.slip.at(p.k - 1))
            msg = m.State(
                robot=r,
                seq=seqs[r],
                stamp_ns=time.time_ns(),
                k=p.k,
                t=p.k * Ts,
                pose=np.asarray(pose_m, float),
                slip_measured=np.clip(slip_m, 0.0, 0.999),
                V_applied=p.V_applied,
                status=status,
                run=run_nonce,
                applied=applied[r],
                ref_k=progress.ref_k[r],
            )
            seqs[r] += 1
            bus.put_message(pubs[r], msg)
            stats.states_published += 1

        try:
            missing = wait_for_services(session, require, wait_peers_s, stop)
            if stop.is_set():
                log("stopped", f"stopped by signal while waiting for {sorted(require)}")
                return stats
            if missing:
                log("error", f"peers not seen within {wait_peers_s} s: {sorted(missing)}")
                raise TimeoutError(
                    f"plant: peers not seen within {wait_peers_s} s: {sorted(missing)}"
                )
            run_info = m.RunInfo(
                seq=0,
                stamp_ns=time.time_ns(),
                scenario=scenario.to_dict(),
                robots=tuple(names),
                clock=clock,
                run=run_nonce,
            )
            bus.put_message(bus.run_info_publisher(session), run_info)
            log("started", f"{robots} robot(s), {steps} steps, clock {clock}")
            missed = {r: 0 for r in names}
            stopped = {r: False for r in names}
            reported = (0, 0, 0, 0)
            period = Ts / max(speed, 1e-9)
            next_tick = time.monotonic()

            last_report = 0.0

            def report_rejections(force: bool = False) -> None:
                """At most one ``rejected`` Event and log line per ``REPORT_S``."""
                nonlocal reported, last_report
                invalid, stale, future, last = inbox.counts()
                foreign = inbox.foreign
                if (invalid, stale, future, foreign) == reported or (
                    not force and time.monotonic() - last_report < REPORT_S
                ):
                    return
                last_report = time.monotonic()
                new_bad = invalid + future + foreign - reported[0] - reported[2] - reported[3]
                reported = (invalid, stale, future, foreign)
                stats.last_rejection = last
                stats.rejected_events += 1
                text = json.dumps(
                    {"invalid": invalid, "stale": stale, "future": future, "foreign": foreign,
                     "last": last}
                )  # fmt: skip
                log("rejected", text)
                if new_bad:
                    _log.warning("plant: %d command(s) refused (%s)", new_bad, last)

            while progress.running:
                k = progress.k
                if stop.is_set():
                    log("stopped", f"stopped by signal at step {k}")
                    break
                heart.beat()
                inbox.begin(k)
                active = progress.active()
                for r in active:
                    publish(r, "safe_stop" if stopped[r] else "ok")
                if clock == "lockstep":
                    inbox.wait_all(
                        active, k, time.monotonic() + step_timeout_s, stop, tick=heart.beat
                    )
                else:
                    next_tick += period
                    late = time.monotonic() - next_tick
                    if late > period:  # overran by more than a period: do not try to catch up
                        next_tick = time.monotonic()
                    while not stop.wait(min(0.25, max(0.0, next_tick - time.monotonic()))):
                        heart.beat()
                        if time.monotonic() >= next_tick:
                            break
                for r in active:
                    cmd = inbox.take(r, k)
                    p = plants[r]
                    if cmd is not None:
                        missed[r] = 0
                        stopped[r] = False
                        p.apply(cmd.V)
                        applied[r] = m.command_digest(cmd)
                        stats.commands_applied += 1
                        continue
                    applied[r] = ""
                    missed[r] += 1
                    hold = clock == "realtime" and missed[r] < watchdog_periods and not stopped[r]
                    if hold:
                        stats.holds += 1
                        p.apply(p.V_applied)
                        continue
                    stats.safe_stops += 1
                    stats.per_robot_safe_stops[r] += 1
                    if not stopped[r]:
                        log("safe_stop", f"{r}: no command for step {k} ({missed[r]} missed)")
                    stopped[r] = True
                    p.apply(np.zeros(2))
                progress.step({r: stopped[r] for r in active})  # a stopped robot's path waits
                for r in active:
                    if r not in progress.active():  # at the end of its path: its last state
                        publish(r, "done")
                stats.steps = k + 1
                for r, kc in inbox.take_conflicts():
                    stats.conflicting_commands += 1
                    log("conflict", json.dumps({"robot": r, "k": kc}))
                    _log.warning("plant: two different commands for %s step %d", r, kc)
                report_rejections()
                if peer_lost.is_set():
                    stats.peers_lost += 1
                    log("peer_lost", f"a controller went away before step {k + 1}")
                    peer_lost.clear()
            for r in progress.active():  # (stopped early, or out of steps: the last state)
                publish(r, "done")
            stats.paused_steps = dict(progress.paused)
            time.sleep(0.05)
            report_rejections(force=True)
            stats.invalid_commands, stats.stale_commands, stats.future_commands, _ = inbox.counts()
            stats.foreign_commands = inbox.foreign
            for r, kc in inbox.take_conflicts():
                stats.conflicting_commands += 1
                log("conflict", json.dumps({"robot": r, "k": kc}))
            log("finished", json.dumps(stats.__dict__))
        finally:
            watcher.undeclare()
            for s in subs:
                s.undeclare()
            token.undeclare()
            time.sleep(0.05)  # let the last messages leave before the session closes
    return stats
