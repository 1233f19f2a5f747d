"""Which steps of a run a service acts on: the run's own bounds on the step index ``k``.

:func:`tubempc.wire.messages.decode` checks a message against the schema (types, shapes, finite,
magnitudes). A schema-valid ``k`` can still be absurd for this run: beyond its last step, or
far ahead of the step in progress (one such state used to make the controller skip every real
state for the rest of the run). :class:`StepFilter` is the controller's step rule, per robot:

- a ``k`` outside ``[0, max_k]`` (the run's steps) is refused (:class:`MessageError`, field
  ``k``: counted as invalid by the caller);
- a ``k`` more than ``max_jump`` steps ahead of the last step answered is refused the same way,
  unless ``resync_after`` states in a row come from such a stream (``k``, ``k + 1``, ...): then
  that stream is the run (a controller cut off for a long time catches up);
- a ``k`` at or behind the last step answered is ``"old"`` (a duplicate, a reordered or a
  delayed state: skipped), unless ``resync_after`` in a row are consecutive steps (``k``,
  ``k + 1``, ...): then the step in progress is behind what was answered (a wrong state had
  been taken) and the filter follows it again (``resyncs`` counts it);
- anything else is ``"new"``: to be answered.

Pure Python, no network: the controller service holds one and asks it for every state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import MessageError

__all__ = ["StepFilter", "MAX_STEP_JUMP", "RESYNC_AFTER"]

MAX_STEP_JUMP = 50
"""Largest forward jump of ``k`` between two answered states of one robot (a legitimate gap is
a few lost states or an outage of a few periods: the faults of ``docs/reliability.md`` jump by
at most ~12)."""

RESYNC_AFTER = 3
"""Consecutive states of one stream after which the filter follows it (see the module)."""


@dataclass
class _Track:
    last: int | None = None  # last step answered
    run_k: int | None = None  # last k of the current run of refused / old states
    run_n: int = 0
    run_ahead: bool = False


@dataclass
class StepFilter:
    """The step rule of one controller (module docstring). ``max_k``: the run's last step
    (``None``: no upper bound but :data:`tubempc.wire.messages.MAX_STEP`)."""

    max_k: int | None = None
    max_jump: int = MAX_STEP_JUMP
    resync_after: int = RESYNC_AFTER
    resyncs: int = 0
    _tracks: dict[str, _Track] = field(default_factory=dict, repr=False)

    def last(self, robot: str) -> int | None:
        """The last step answered for ``robot`` (``None``: none yet)."""
        t = self._tracks.get(robot)
        return None if t is None else t.last

    def forget(self, robot: str) -> None:
        """Start ``robot`` afresh (a new plant run)."""
        self._tracks.pop(robot, None)

    def _run(self, t: _Track, k: int, ahead: bool) -> bool:
        """Extend the run of refused (``ahead``) or old states by ``k``; True once it is long
        enough to follow."""
        if t.run_k is not None and t.run_ahead == ahead and k == t.run_k + 1:
            t.run_n += 1
        else:
            t.run_n = 1
        t.run_k, t.run_ahead = k, ahead
        if t.run_n >= self.resync_after:
            t.run_k, t.run_n = None, 0
            self.resyncs += 1
            return True
        return False

    def classify(self, robot: str, k: int) -> str:
        """``"new"`` or ``"old"`` for a state of ``robot`` at step ``k``; raises
        :class:`MessageError` (field ``k``) for a step this run cannot be at. Nothing is
        remembered as answered until :meth:`answered`."""
        if self.max_k is not None and not 0 <= k <= self.max_k:
            raise MessageError(f"step {k} outside this run's [0, {self.max_k}]", field="k")
        t = self._tracks.setdefault(robot, _Track())
        if t.last is None:
            return "new"
        if k > t.last + self.max_jump:
            if self._run(t, k, ahead=True):
                return "new"
            raise MessageError(
                f"step {k} is more than {self.max_jump} steps ahead of step {t.last}", field="k"
            )
        if k <= t.last:
            return "new" if self._run(t, k, ahead=False) else "old"
        t.run_k, t.run_n = None, 0
        return "new"

    def answered(self, robot: str, k: int) -> int | None:
        """Record that step ``k`` of ``robot`` is answered; returns the previous step answered
        (``None``: the first), so the caller sees a gap."""
        t = self._tracks.setdefault(robot, _Track())
        previous, t.last = t.last, k
        return previous
