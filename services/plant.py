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

A command is applied only if its step ``k`` is the one the plant is at: duplicated, reordered
or late commands are never applied (counted as ``stale``).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from tubempc import keys
from tubempc import messages as m
from tubempc.scenario import Scenario
from tubempc.sim import Plant

from . import bus
from .common import EventLog, wait_for_services

__all__ = ["PlantStats", "main", "robot_names"]

SERVICE = "plant"


def robot_names(n: int, prefix: str = "r") -> list[str]:
    """``["r0", "r1", ...]``: the robot ids of a fleet of ``n``."""
    return [f"{prefix}{i}" for i in range(n)]


@dataclass
class PlantStats:
    steps: int = 0
    states_published: int = 0
    commands_applied: int = 0
    safe_stops: int = 0
    stale_commands: int = 0
    invalid_commands: int = 0
    per_robot_safe_stops: dict = field(default_factory=dict)


class _Inbox:
    """Zenoh callback target: the newest valid command of each robot (validated here: cheap)."""

    def __init__(self, robots: list[str]):
        self._lock = threading.Lock()
        self._cmd: dict[str, m.Command] = {}
        self._robots = set(robots)
        self.invalid = 0
        self.arrived = threading.Condition(self._lock)

    def __call__(self, sample) -> None:
        try:
            robot = keys.robot_of(str(sample.key_expr))
            cmd = m.decode(bytes(sample.payload), m.Command)
            if cmd.robot != robot or robot not in self._robots:
                raise m.MessageError("robot id does not match the key", field="robot")
        except (m.MessageError, ValueError):
            with self._lock:
                self.invalid += 1
            return
        with self.arrived:
            self._cmd[robot] = cmd
            self.arrived.notify_all()

    def take(self, robot: str, k: int) -> tuple[m.Command | None, bool]:
        """(the command answering step k, whether a command for another step was there)."""
        with self._lock:
            cmd = self._cmd.get(robot)
            if cmd is None:
                return None, False
            if cmd.k == k:
                del self._cmd[robot]
                return cmd, False
            if cmd.k < k:
                del self._cmd[robot]
            return None, True

    def wait_all(self, robots: list[str], k: int, deadline: float) -> None:
        with self.arrived:
            while True:
                if all(self._cmd.get(r) is not None and self._cmd[r].k >= k for r in robots):
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self.arrived.wait(left)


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
        inbox = _Inbox(names)
        subs = [session.declare_subscriber(keys.cmd(r), inbox) for r in names]
        pubs = {r: bus.state_publisher(session, r) for r in names}
        token = bus.declare_alive(session, SERVICE)
        peer_lost = threading.Event()
        watcher = bus.watch_alive(
            session,
            None,
            lambda svc, alive: (not alive and svc.startswith("controller")) and peer_lost.set(),
            history=False,
        )
        seqs = {r: 0 for r in names}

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
            )
            seqs[r] += 1
            bus.put_message(pubs[r], msg)
            stats.states_published += 1

        try:
            missing = wait_for_services(session, require, wait_peers_s, stop)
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
            )
            bus.put_message(bus.run_info_publisher(session), run_info)
            log("started", f"{robots} robot(s), {steps} steps, clock {clock}")
            missed = {r: 0 for r in names}
            period = Ts / max(speed, 1e-9)
            next_tick = time.monotonic()
            for k in range(steps):
                if stop.is_set():
                    log("stopped", f"stopped by signal at step {k}")
                    break
                for r in names:
                    publish(r)
                if clock == "lockstep":
                    inbox.wait_all(names, k, time.monotonic() + step_timeout_s)
                else:
                    next_tick += period
                    stop.wait(max(0.0, next_tick - time.monotonic()))
                for r in names:
                    cmd, stale = inbox.take(r, k)
                    stats.stale_commands += int(stale)
                    p = plants[r]
                    if cmd is not None:
                        missed[r] = 0
                        p.apply(cmd.V)
                        stats.commands_applied += 1
                        continue
                    missed[r] += 1
                    hold = clock == "realtime" and missed[r] < watchdog_periods
                    if not hold:
                        stats.safe_stops += 1
                        stats.per_robot_safe_stops[r] += 1
                        if missed[r] == (1 if clock == "lockstep" else watchdog_periods):
                            log("safe_stop", f"{r}: no command for step {k}")
                    p.apply(p.V_applied if hold else np.zeros(2))
                stats.steps = k + 1
                if peer_lost.is_set():
                    log("peer_lost", f"a controller went away before step {k + 1}")
                    peer_lost.clear()
            for r in names:
                publish(r, "done")
            stats.invalid_commands = inbox.invalid
            log("finished", str(stats.__dict__))
        finally:
            watcher.undeclare()
            for s in subs:
                s.undeclare()
            token.undeclare()
            time.sleep(0.05)  # let the last messages leave before the session closes
    return stats
