"""The plant side of the loop, without a network: which command a plant applies to step ``k``,
and what it does when none came.

- :class:`CommandInbox` takes every command payload as it arrives (from any thread: the
  service's Zenoh callback hands it ``(key, payload)``) and keeps, per robot, the one valid
  command answering the step the plant is at. Everything else is counted and dropped on
  arrival: ``invalid`` (not a ``Command`` for this key's robot), ``foreign`` (another run's),
  ``other_design`` (a design other than the run's: the run is bound to the design of the first
  command it takes, so a peer with a controller's credentials but another design can neither
  pre-empt nor replace the run's controller; each such design is reported once,
  :meth:`CommandInbox.take_designs`),
  ``stale`` (its step is decided: a duplicate, a reordered or a late command), ``future`` (a
  step not yet published); two different commands for one step are a ``conflict``.
- :class:`CommandPolicy` decides each robot's step from what the inbox gave: apply the command;
  without one, in the realtime clock, hold the last input for up to ``watchdog_periods - 1``
  periods in a row, and while fewer than half of the last ``watchdog_window`` periods were
  missed (a stream that loses two periods in three, each command a real one, never holds a
  robot on stale set-points for long); otherwise (and always in lockstep) a safe stop (the
  robot's ``V = 0``; a system's safe input, its reference input) until a command returns.

- :class:`PlantSteps` is one run of the plant with both: its agents' simulators, the states it
  publishes (the run's nonce, the digest and arrival of the command applied last, the
  reference sample each agent is at: :class:`~tubempc.loop.progress.PathProgress`) and each
  step decided and applied. The plant service drives it on the bus (``services/plant.py``),
  the in-process loop in one process (:mod:`tubempc.loop.lockstep`).

All serve any run: the robot's :class:`~tubempc.wire.messages.Command` or a system's
:class:`~tubempc.wire.messages.SystemCommand` (``command_type``).
"""

from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..wire import keys
from ..wire import messages as m
from .progress import PathProgress

__all__ = ["CommandInbox", "CommandPolicy", "Decision", "PlantSteps"]


class CommandInbox:
    """Per robot, the one valid command answering the step the plant is at (see the module
    docstring); thread-safe."""

    def __init__(self, robots, run: str = "", command_type: type[m.Message] = m.Command):
        self._lock = threading.Lock()
        self.command_type = command_type
        self.run = run  # this run's nonce: a command of any other run is refused (foreign)
        self.foreign = 0
        self.other_design = 0
        self.design: str | None = None  # the run's design (of the first command taken)
        self._designs_seen: dict[str, None] = {}  # other designs, each reported once
        self._designs_new: list[str] = []
        self.conflicts: list[tuple[str, int]] = []  # (robot, k): two different commands
        self._taken: dict[str, tuple[int, str]] = {}  # robot -> (k, digest) decided last
        self.arrived = threading.Condition(self._lock)
        self._robots = set(robots)
        self._cmd: dict[str, m.Command] = {}
        self._arrived: dict[str, int] = {}  # robot -> when its waiting command came [ns]
        self.taken_arrival: dict[str, int] = {}  # robot -> when the command taken last came
        self._step = 0
        self._closed: dict[str, int] = {r: -1 for r in robots}
        self.invalid = 0
        self.stale = 0
        self.future = 0
        self.last_error = ""

    def put(self, key: str, payload: bytes, arrived_ns: int = 0) -> None:
        """One arriving payload on ``key`` (``arrived_ns``: when, by the plant's clock; the
        state after the step it decides says so); never raises (a bad one is counted)."""
        try:
            robot = keys.robot_of(key)
            cmd = m.decode(payload, self.command_type)
            if cmd.robot != robot or robot not in self._robots:
                raise m.MessageError("robot id does not match the key", field="robot")
        except Exception as e:  # noqa: BLE001 - a callback's input: counted, never raised
            with self._lock:
                self.invalid += 1
                self.last_error = f"{str(key)[:100]}: {e}"[:500]
            return
        with self.arrived:
            if cmd.run != self.run:
                self.foreign += 1
                self.last_error = f"{key}: command of run {cmd.run[:20]!r}, not this run's"
                return
            if self.design is not None and cmd.design_hash != self.design:
                self._other_design(key, cmd.design_hash)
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
                self._arrived[robot] = int(arrived_ns)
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
            arrived = self._arrived.pop(robot, 0)
            cmd = cmd if cmd is not None and cmd.k == k else None
            self.taken_arrival[robot] = arrived if cmd is not None else 0
            if cmd is not None:
                self._taken[robot] = (k, m.command_digest(cmd))
                if self.design is None:  # the run's design from now on
                    self.design = cmd.design_hash
                    for r, waiting in list(self._cmd.items()):  # (came before it was bound)
                        if waiting.design_hash != self.design:
                            del self._cmd[r]
                            self._arrived.pop(r, None)
                            self._other_design(keys.cmd(r), waiting.design_hash)
            return cmd

    def _other_design(self, key: str, design: str) -> None:
        """Count a command of another design than the run's (the lock held)."""
        self.other_design += 1
        self.last_error = (f"{key}: command of design {design[:12]!r}, not the run's "
                           f"{(self.design or '')[:12]!r}")  # fmt: skip
        if design not in self._designs_seen and len(self._designs_seen) < 100:
            self._designs_seen[design] = None
            self._designs_new.append(design)

    def take_designs(self) -> list[str]:
        """The designs other than the run's that commands came with, since the last call
        (each once)."""
        with self._lock:
            out, self._designs_new = self._designs_new, []
            return out

    def take_conflicts(self) -> list[tuple[str, int]]:
        """The ``(robot, k)`` of the conflicts since the last call."""
        with self._lock:
            out, self.conflicts = self.conflicts, []
            return out

    def wait_all(self, robots, k: int, deadline: float, stop=None, poll_s: float = 0.05,
                 tick=None) -> None:  # fmt: skip
        """Wait until every robot's command is in, ``deadline`` (monotonic) passes or
        ``stop`` is set; ``tick()`` (the heartbeat) is called every ``poll_s`` meanwhile,
        outside the lock."""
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
        """``(invalid, stale, future, last_error)``."""
        with self._lock:
            return self.invalid, self.stale, self.future, self.last_error


@dataclass(frozen=True, slots=True)
class Decision:
    """What the plant does with one robot at one step: ``action`` is ``"apply"``, ``"hold"``
    or ``"stop"``; ``V`` the input to apply (the robot's set-points, a system's ``u``);
    ``missed`` the periods without a command in a row; ``first_stop`` when this step starts a
    safe stop (the plant logs it once)."""

    action: str
    V: np.ndarray
    missed: int = 0
    first_stop: bool = False


class CommandPolicy:
    """Per robot: apply, hold or stop (the module docstring). ``clock`` is ``"lockstep"`` or
    ``"realtime"``; ``watchdog_periods`` missed periods in a row stop a realtime robot, and
    so does missing half of the last ``watchdog_window`` periods (default: four times
    ``watchdog_periods``)."""

    def __init__(self, robots, clock: str, watchdog_periods: int = 3,
                 watchdog_window: int | None = None):  # fmt: skip
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, not {clock!r}")
        self.clock = clock
        self.watchdog_periods = int(watchdog_periods)
        window = 4 * self.watchdog_periods if watchdog_window is None else int(watchdog_window)
        if window < 1:
            raise ValueError(f"watchdog_window must be >= 1, not {watchdog_window!r}")
        self.watchdog_window = window
        self.missed = {r: 0 for r in robots}
        self.stopped = {r: False for r in robots}
        # per robot, the last `window` periods as bits (1: missed) and how many are set
        self._recent = {r: 0 for r in robots}
        self._recent_missed = {r: 0 for r in robots}

    def _remember(self, robot: str, missed: bool) -> int:
        """Shift this period into the robot's window; the periods missed in it."""
        w = self.watchdog_window
        bits = self._recent.get(robot, 0)
        n = self._recent_missed.get(robot, 0) - ((bits >> (w - 1)) & 1)
        bits = ((bits << 1) | int(missed)) & ((1 << w) - 1)
        self._recent[robot], self._recent_missed[robot] = bits, n + int(missed)
        return n + int(missed)

    def decide(self, robot: str, cmd: m.Message | None, V_applied, safe=None) -> Decision:
        """The decision for ``robot`` given the command the inbox gave (or ``None``), the
        input it applied last, and the input of a safe stop (``safe``; the robot's ``V = 0``
        by default)."""
        if cmd is not None:
            self._remember(robot, False)
            self.missed[robot] = 0
            self.stopped[robot] = False
            return Decision("apply", np.asarray(cmd.input, float))
        in_window = self._remember(robot, True)
        self.missed[robot] += 1
        n = self.missed[robot]
        if (self.clock == "realtime" and n < self.watchdog_periods and not self.stopped[robot]
                and 2 * in_window < self.watchdog_window):  # fmt: skip
            return Decision("hold", np.asarray(V_applied, float), n)
        first = not self.stopped[robot]
        self.stopped[robot] = True
        stop = np.zeros(2) if safe is None else np.asarray(safe, float)
        return Decision("stop", stop, n, first)


class PlantSteps:
    """One run of the plant, without a network (the module docstring): ``spec`` the run's
    :class:`~tubempc.loop.spec.RunSpec`, ``names`` its agents, ``steps`` the reference's
    steps, the ``clock`` and watchdog of its :class:`CommandPolicy`; ``plants`` (agent →
    simulator) in place of the kind's (``spec.make_plant``); ``run`` its nonce (a fresh one
    by default), which every state carries and every command must."""

    def __init__(self, spec, names, steps: int, clock: str, watchdog_periods: int = 3, *,
                 plants=None, run: str | None = None):  # fmt: skip
        self.spec, self.names = spec, list(names)
        self.plants = plants or {r: spec.make_plant(i) for i, r in enumerate(self.names)}
        self.run = run if run is not None else secrets.token_hex(8)
        self.inbox = CommandInbox(self.names, self.run, spec.command_type)
        self.policy = CommandPolicy(self.names, clock, watchdog_periods)
        self.progress = PathProgress(self.names, steps)
        self.seqs = dict.fromkeys(self.names, 0)
        self.applied = dict.fromkeys(self.names, "")  # digest of the command applied last
        self.arrival = dict.fromkeys(self.names, 0)  # and when it came, by the plant's clock
        # what the run did (the plant's closing statistics): steps decided, states made,
        # agent-steps applied, held and stopped, and each agent's stops
        self.steps = self.states_published = 0
        self.commands_applied = self.holds = self.safe_stops = 0
        self.safe_stops_of = dict.fromkeys(self.names, 0)

    def counts(self) -> dict:
        """What the run did so far, as the plant's closing statistics name it."""
        return {"steps": self.steps, "states_published": self.states_published,
                "commands_applied": self.commands_applied, "safe_stops": self.safe_stops,
                "holds": self.holds, "per_robot_safe_stops": dict(self.safe_stops_of),
                "paused_steps": dict(self.progress.paused)}  # fmt: skip

    def run_info(self, stamp_ns: int) -> m.RunInfo:
        """The run's announcement: what it runs, its agents, clock and nonce."""
        return m.RunInfo(seq=0, stamp_ns=stamp_ns, scenario=self.spec.describe(),
                         robots=tuple(self.names), clock=self.policy.clock,
                         run=self.run)  # fmt: skip

    def state(self, agent: str, stamp_ns: int, status: str | None = None) -> m.Message:
        """The state ``agent`` publishes now (its next sequence number): ``status`` ``"ok"``,
        ``"safe_stop"`` while the plant stops it (the default says which), or ``"done"``."""
        if status is None:
            status = "safe_stop" if self.policy.stopped[agent] else "ok"
        msg = self.spec.state_message(self.plants[agent], agent, self.seqs[agent], stamp_ns,
                                      status, self.run, self.applied[agent],
                                      self.progress.ref_k[agent])  # fmt: skip
        self.seqs[agent] += 1
        self.states_published += 1
        return m.with_arrival(msg, self.arrival[agent])

    def apply(self, k: int, active) -> tuple[dict, list[str]]:
        """Step ``k`` of every ``active`` agent: the command the inbox holds for it applied,
        or held, or a safe stop (:class:`CommandPolicy`); then the references advance
        (a stopped agent's waits). Returns each agent's ``(command or None, Decision)`` and
        the agents that reached the end of their reference (each then publishes its last
        state, ``"done"``)."""
        spec, decided = self.spec, {}
        for r in active:
            cmd = self.inbox.take(r, k)
            p = self.plants[r]
            d = self.policy.decide(r, cmd, spec.held_input(p),
                                   spec.safe_input(p, self.progress.ref_k[r]))  # fmt: skip
            p.apply(d.V)
            applied = d.action == "apply"
            self.applied[r] = m.command_digest(cmd) if applied else ""
            self.arrival[r] = self.inbox.taken_arrival.get(r, 0) if applied else 0
            decided[r] = (cmd, d)
            if applied:
                self.commands_applied += 1
            elif d.action == "hold":
                self.holds += 1
            else:
                self.safe_stops += 1
                self.safe_stops_of[r] += 1
        self.steps = k + 1
        self.progress.step({r: self.policy.stopped[r] for r in active})
        still = set(self.progress.active())
        return decided, [r for r in active if r not in still]
