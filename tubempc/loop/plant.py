"""The plant side of the loop, without a network: which command a plant applies to step ``k``,
and what it does when none came.

- :class:`CommandInbox` takes every command payload as it arrives (from any thread: the
  service's Zenoh callback hands it ``(key, payload)``) and keeps, per robot, the one valid
  command answering the step the plant is at. Everything else is counted and dropped on
  arrival: ``invalid`` (not a ``Command`` for this key's robot), ``foreign`` (another run's),
  ``stale`` (its step is decided: a duplicate, a reordered or a late command), ``future`` (a
  step not yet published); two different commands for one step are a ``conflict``.
- :class:`CommandPolicy` decides each robot's step from what the inbox gave: apply the command;
  without one, in the realtime clock, hold the last input for up to ``watchdog_periods - 1``
  periods; otherwise (and always in lockstep) a safe stop (the robot's ``V = 0``; a system's
  safe input, its reference input) until a command returns.

Both serve any run: the robot's :class:`~tubempc.wire.messages.Command` or a system's
:class:`~tubempc.wire.messages.SystemCommand` (``command_type``).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from ..wire import keys
from ..wire import messages as m

__all__ = ["CommandInbox", "CommandPolicy", "Decision"]


class CommandInbox:
    """Per robot, the one valid command answering the step the plant is at (see the module
    docstring); thread-safe."""

    def __init__(self, robots, run: str = "", command_type: type[m.Message] = m.Command):
        self._lock = threading.Lock()
        self.command_type = command_type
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

    def put(self, key: str, payload: bytes) -> None:
        """One arriving payload on ``key``; never raises (a bad one is counted)."""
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
    ``"realtime"``; ``watchdog_periods`` missed periods in a row stop a realtime robot."""

    def __init__(self, robots, clock: str, watchdog_periods: int = 3):
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, not {clock!r}")
        self.clock = clock
        self.watchdog_periods = int(watchdog_periods)
        self.missed = {r: 0 for r in robots}
        self.stopped = {r: False for r in robots}

    def decide(self, robot: str, cmd: m.Message | None, V_applied, safe=None) -> Decision:
        """The decision for ``robot`` given the command the inbox gave (or ``None``), the
        input it applied last, and the input of a safe stop (``safe``; the robot's ``V = 0``
        by default)."""
        if cmd is not None:
            self.missed[robot] = 0
            self.stopped[robot] = False
            return Decision("apply", np.asarray(cmd.input, float))
        self.missed[robot] += 1
        n = self.missed[robot]
        if self.clock == "realtime" and n < self.watchdog_periods and not self.stopped[robot]:
            return Decision("hold", np.asarray(V_applied, float), n)
        first = not self.stopped[robot]
        self.stopped[robot] = True
        stop = np.zeros(2) if safe is None else np.asarray(safe, float)
        return Decision("stop", stop, n, first)
