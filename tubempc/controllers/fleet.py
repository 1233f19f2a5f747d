"""Many agents' controllers stepped together: what a controller process runs.

:class:`FleetStepper` takes the controllers and observations of the agents whose states
arrived together — one agent is a batch of one — and answers each. Controllers that share a
``batch_key`` (the robot's online tube MPCs of one configuration) are stepped as one batch by
their class's ``step_batch`` (:func:`tubempc.controllers.robot.step_online_batch`: one tube
computation and one block-diagonal QP for all of them, answered in columns); every other
controller, and every agent of a group smaller than ``min_batch``, is stepped on its own. The
answers are the same either way (to the QP tolerance), so batching is a matter of cost only.

A controller that batches has, besides :class:`~tubempc.controllers.base.Controller`'s
``step``: ``batch_key`` (a string; ``None``: always alone), ``core`` (its
:class:`~tubempc.tube_mpc.OnlineTubeMPC`), ``inputs_of(observations)`` (their batch form) and
``step_batch(batch, ctrls, inputs)`` (columns with ``index``, ``results`` and ``answer(p)``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..tube_mpc import BatchTubeMPC
from .base import Controller

__all__ = ["FleetStepper", "Answers"]


@dataclass
class Answers:
    """The answers of :meth:`FleetStepper.step`: ``blocks``, the agents answered in columns
    (one per batch: its ``index`` into the batch, its ``answer(p)``), and ``results``, every
    other agent: index → its answer or the exception its step raised."""

    blocks: list = field(default_factory=list)
    results: dict = field(default_factory=dict)

    def items(self):
        """``(j, answer)`` of every agent: the blocks' rows, then the others by index (an
        answer may be an exception)."""
        for block in self.blocks:
            for p, j in enumerate(block.index.tolist()):
                yield j, block.answer(p)
        yield from sorted(self.results.items())

    def as_list(self) -> list:
        """The answers in the agents' order (``[answer of agent 0, ...]``)."""
        return [a for _, a in sorted(self.items(), key=lambda ja: ja[0])]


class FleetStepper:
    """Steps a fleet's controllers, batching those that can share work.

    ``min_batch``: the smallest group stepped as a batch (below it stepping each alone is
    cheaper: a stack's fixed cost is about one robot's step). ``batches``/``batched``/
    ``single`` count what was done; ``batch_errors`` counts batches that raised as a whole and
    were stepped robot by robot instead; ``setups`` the PIQP set-ups of the batch stacks.
    """

    def __init__(self, min_batch: int = 4):
        self.min_batch = max(2, int(min_batch))
        self._batchers: dict[str, BatchTubeMPC] = {}
        self._setups_before = 0  # of batchers dropped since
        self.batches = self.batched = self.single = self.batch_errors = 0

    def _batcher(self, ctrl) -> BatchTubeMPC:
        key = ctrl.batch_key
        b = self._batchers.get(key)
        if b is None:
            if len(self._batchers) >= 16:  # configurations come and go only with scenarios
                self._setups_before += sum(b.setups for b in self._batchers.values())
                self._batchers.clear()
            b = self._batchers[key] = BatchTubeMPC(ctrl.core.cfg)
        return b

    @property
    def setups(self) -> int:
        return self._setups_before + sum(b.setups for b in self._batchers.values())

    def _groups(self, ctrls: Sequence[Controller]) -> list[list[int]]:
        """Indices of the controllers that can be stepped as one batch, per ``batch_key``
        (groups smaller than ``min_batch`` are left out)."""
        groups: dict[str, list[int]] = {}
        for j, c in enumerate(ctrls):
            key = getattr(c, "batch_key", None)
            if key is not None:
                groups.setdefault(key, []).append(j)
        return [idx for idx in groups.values() if len(idx) >= self.min_batch]

    def prepare(self, ctrls: Sequence[Controller]) -> None:
        """Set up now what stepping this fleet (or any part of it) as batches will use: a
        service serving a known fleet calls it before its first state, so that no solver is set
        up and nothing more is allocated while it serves (~0.1 s for a stepper's 16 stacks)."""
        for idx in self._groups(ctrls):
            self._batcher(ctrls[idx[0]]).prepare(len(idx))

    def step(
        self,
        ctrls: Sequence[Controller],
        observations: Sequence,
        inputs: Callable[[], object] | None = None,
    ) -> Answers:
        """One answer per agent (``ctrls[j]`` answers ``observations[j]``), or the exception
        its step raised: one agent's failure never stops another's answer.

        ``observations`` is indexed only for the agents stepped alone (it may build them
        lazily); ``inputs()``, when given, is the batch form of every agent (what
        ``inputs_of(observations)`` would give, straight from the states: a fleet's burst
        needs no observation object per agent), taken only when some group is batched."""
        if len(ctrls) != len(observations):
            raise ValueError("one observation per controller")
        out = Answers()
        alone = set(range(len(ctrls)))
        groups = self._groups(ctrls)
        every = inputs() if groups and inputs is not None else None
        for idx in groups:
            c0 = ctrls[idx[0]]
            sel = np.asarray(idx)
            try:
                rows = (every.take(sel) if every is not None
                        else c0.inputs_of([observations[j] for j in idx]))  # fmt: skip
                cols = c0.step_batch(self._batcher(c0), [ctrls[j] for j in idx], rows)
            except Exception:  # noqa: BLE001 - before any state changed: agent by agent
                self.batch_errors += 1
                continue
            self.batches += 1
            self.batched += len(idx)
            cols.index = sel[cols.index]
            out.results.update({int(sel[j]): r for j, r in cols.results.items()})
            cols.results = {}
            out.blocks.append(cols)
            alone.difference_update(idx)
        for j in sorted(alone):
            self.single += 1
            try:
                out.results[j] = ctrls[j].step(observations[j])
            except Exception as e:  # noqa: BLE001 - reported per agent by the caller
                out.results[j] = e
        return out
