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

from tubempc.loop import RejectionReport
from tubempc.loop.plant import CommandInbox, CommandPolicy
from tubempc.loop.spec import RunSpec, as_spec
from tubempc.progress import PathProgress
from tubempc.scenario import Scenario
from tubempc.wire import keys
from tubempc.wire import messages as m

from . import bus
from .common import EventLog, Heartbeat, wait_for_services

__all__ = ["PlantStats", "main", "robot_names", "agent_prefix"]

SERVICE = "plant"
_log = logging.getLogger("tubempc.plant")
REPORT_S = 0.5
"""Shortest interval between two ``rejected`` Events / log lines [s]."""


def robot_names(n: int, prefix: str = "r") -> list[str]:
    """``["r0", "r1", ...]``: the robot ids of a fleet of ``n`` (a system's agents:
    ``prefix="a"``, ``a0, a1, ...``)."""
    return [f"{prefix}{i}" for i in range(n)]


def agent_prefix(kind: str) -> str:
    """The id prefix of a run's agents: ``r`` for the robot's, ``a`` for any system's."""
    return "r" if kind == "robot" else "a"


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


def main(
    conf,
    spec: RunSpec | Scenario,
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
    """Run the plant of ``robots`` agents of ``spec`` (a :class:`~tubempc.loop.spec.RunSpec`,
    or a robot scenario) on the bus; returns statistics."""
    CommandPolicy([], clock)  # (an unknown clock is refused before anything starts)
    spec = as_spec(spec)
    names = robot_names(robots, agent_prefix(spec.kind))
    plants = {r: spec.make_plant(i) for i, r in enumerate(names)}
    steps = min(p.steps for p in plants.values())
    if max_steps is not None:
        steps = min(steps, int(max_steps))
    stats = PlantStats(per_robot_safe_stops={r: 0 for r in names})
    Ts = spec.Ts
    with bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        log = EventLog(session, SERVICE)
        # This run's nonce: in the RunInfo, every State, and every Command answering one (so
        # that a recording, and the plant, tell this run's commands from any other's).
        run_nonce = secrets.token_hex(8)
        # Which command applies to which step, and what happens without one, are the core's
        # rules (tubempc.loop.plant); the callback only hands the bytes over.
        inbox = CommandInbox(names, run_nonce, spec.command_type)

        def on_command(sample) -> None:  # a Zenoh callback: never raises
            try:
                inbox.put(str(sample.key_expr), bytes(sample.payload))
            except Exception:  # noqa: BLE001 - counted; the plant goes on
                inbox.invalid += 1

        subs = [session.declare_subscriber(keys.cmd(r), on_command) for r in names]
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
            msg = spec.state_message(plants[r], r, seqs[r], time.time_ns(), status, run_nonce,
                                     applied[r], progress.ref_k[r])  # fmt: skip
            seqs[r] += 1
            bus.put_message(pubs[r], msg)
            stats.states_published += 1

        # The run's announcement: served on request from now on (a controller started with
        # --from-run asks for it before it declares itself, one that starts again asks again),
        # and published once every peer is up (the recorder keeps it).
        run_info = m.RunInfo(
            seq=0,
            stamp_ns=time.time_ns(),
            scenario=spec.describe(),
            robots=tuple(names),
            clock=clock,
            run=run_nonce,
        )
        announced = m.encode(run_info)
        subs.append(session.declare_queryable(
            keys.RUN_INFO, lambda query: query.reply(keys.RUN_INFO, announced)
        ))  # fmt: skip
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
            bus.put_message(bus.run_info_publisher(session), run_info)

            what = "robot(s)" if spec.kind == "robot" else f"agent(s) of {spec.name}"
            log("started", f"{robots} {what}, {steps} steps, clock {clock}")
            policy = CommandPolicy(names, clock, watchdog_periods)
            stopped = policy.stopped  # robot -> in a safe stop
            period = Ts / max(speed, 1e-9)
            next_tick = time.monotonic()

            rejections = RejectionReport(REPORT_S)

            def report_rejections(force: bool = False) -> None:
                """A ``rejected`` Event (at most one per ``REPORT_S``) when refusals were
                counted; a log line when some were not merely stale."""
                invalid, stale, future, last = inbox.counts()
                counts = (invalid, stale, future, inbox.foreign)
                if not rejections.update(counts, force):
                    return
                was = rejections.previous
                new_bad = sum(counts) - sum(was) - (stale - was[1])
                stats.last_rejection = last
                stats.rejected_events += 1
                text = json.dumps(
                    {"invalid": invalid, "stale": stale, "future": future,
                     "foreign": inbox.foreign, "last": last}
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
                    d = policy.decide(r, cmd, spec.held_input(p),
                                      spec.safe_input(p, progress.ref_k[r]))
                    p.apply(d.V)
                    applied[r] = m.command_digest(cmd) if d.action == "apply" else ""
                    if d.action == "apply":
                        stats.commands_applied += 1
                    elif d.action == "hold":
                        stats.holds += 1
                    else:
                        stats.safe_stops += 1
                        stats.per_robot_safe_stops[r] += 1
                        if d.first_stop:
                            log("safe_stop", f"{r}: no command for step {k} ({d.missed} missed)")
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
