"""Many robots' controllers stepped together: what a fleet controller process runs.

:class:`FleetStepper` takes the controllers and observations of the robots whose states
arrived together and answers each. Online tube MPCs of one configuration are stepped as one
batch (:func:`tubempc.controllers.robot.step_online_batch`: one tube computation and one
block-diagonal QP for all of them); every other controller, and every robot of a group smaller
than ``min_batch``, is stepped on its own. The answers are the same either way (to the QP
tolerance), so batching is a matter of cost only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..tube_mpc import BatchTubeMPC, OnlineTubeMPC
from .base import Command, Controller, Observation, ReferenceWindow
from .robot import OnlineTubeController, RobotColumns, step_online_batch, step_online_burst

__all__ = ["FleetStepper", "BurstAnswers"]


@dataclass
class BurstAnswers:
    """The answers of :meth:`FleetStepper.step_burst`: ``blocks``, the robots answered in
    columns (one :class:`~tubempc.controllers.robot.RobotColumns` per batch, its ``index``
    into the burst), and ``results``, every other robot of the burst: index → its
    :class:`Command` or the exception its step raised."""

    blocks: list[RobotColumns] = field(default_factory=list)
    results: dict = field(default_factory=dict)


class FleetStepper:
    """Steps a fleet's controllers, batching those that can share work.

    ``min_batch``: the smallest group stepped as a batch (below it the per-robot path is
    cheaper: a stack's fixed cost is about one robot's step). ``batches``/``batched``/
    ``single`` count what was done; ``batch_errors`` counts batches that raised as a whole and
    were stepped robot by robot instead; ``setups`` the PIQP set-ups of the batch stacks.
    """

    def __init__(self, min_batch: int = 4):
        self.min_batch = max(2, int(min_batch))
        self._batchers: dict[str, BatchTubeMPC] = {}
        self._setups_before = 0  # of batchers dropped since
        self.batches = self.batched = self.single = self.batch_errors = 0

    def _batcher(self, ctrl: OnlineTubeController) -> BatchTubeMPC:
        key = ctrl.core.batch_key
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
        """Indices of the controllers that can be stepped as one batch, per configuration
        (groups smaller than ``min_batch`` are left out)."""
        groups: dict[str, list[int]] = {}
        for j, c in enumerate(ctrls):
            if (
                isinstance(c, OnlineTubeController)
                and type(c.core) is OnlineTubeMPC
                and c.core.cfg.formulation == "sparse"
            ):
                groups.setdefault(c.core.batch_key, []).append(j)
        return [idx for idx in groups.values() if len(idx) >= self.min_batch]

    def prepare(self, ctrls: Sequence[Controller]) -> None:
        """Set up now what stepping this fleet (or any part of it) as batches will use: a
        service serving a known fleet calls it before its first state, so that no solver is set
        up and nothing more is allocated while it serves (~0.1 s for a stepper's 16 stacks)."""
        for idx in self._groups(ctrls):
            self._batcher(ctrls[idx[0]]).prepare(len(idx))

    def step(
        self, ctrls: Sequence[Controller], observations: Sequence[Observation]
    ) -> list[Command | Exception]:
        """One command per robot (``ctrls[j]`` answers ``observations[j]``), or the exception
        its step raised: one robot's failure never stops another's command."""
        if len(ctrls) != len(observations):
            raise ValueError("one observation per controller")
        out: list[Command | Exception | None] = [None] * len(ctrls)
        alone = set(range(len(ctrls)))
        for idx in self._groups(ctrls):
            batch = self._batcher(ctrls[idx[0]])
            try:
                res = step_online_batch(
                    batch, [ctrls[j] for j in idx], [observations[j] for j in idx]
                )
            except Exception:  # noqa: BLE001 - before any state changed: robot by robot
                self.batch_errors += 1
                continue
            self.batches += 1
            self.batched += len(idx)
            for j, r in zip(idx, res):
                out[j] = r
                alone.discard(j)
        for j in sorted(alone):
            self.single += 1
            try:
                out[j] = ctrls[j].step(observations[j])
            except Exception as e:  # noqa: BLE001 - reported per robot by the caller
                out[j] = e
        return out  # type: ignore[return-value]

    def step_burst(
        self,
        ctrls: Sequence[Controller],
        ks,
        ts,
        poses,
        slips,
        ref_pose,
        ref_v_r,
        ref_v_l,
    ) -> BurstAnswers:
        """:meth:`step` for a burst given as arrays (row ``j``: robot ``j``'s step, time,
        pose, slip and reference window ``ref_pose (M, N'+1, 3)``, ``ref_v_r``, ``ref_v_l
        (M, N'+1)``, ``N'`` at least every controller's horizon), answered in columns where
        a batch allows (:func:`~tubempc.controllers.robot.step_online_burst`): the same
        commands, without a per-robot object for the batched ones."""
        out = BurstAnswers()
        alone = set(range(len(ctrls)))
        for idx in self._groups(ctrls):
            batch = self._batcher(ctrls[idx[0]])
            sel = np.asarray(idx)
            try:
                cols = step_online_burst(
                    batch, [ctrls[j] for j in idx], [ks[j] for j in idx],
                    [ts[j] for j in idx], poses[sel], slips[sel], ref_pose[sel],
                    ref_v_r[sel], ref_v_l[sel],
                )
            except Exception:  # noqa: BLE001 - before any state changed: robot by robot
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
            c = ctrls[j]
            try:
                H = c.horizon + 1
                window = ReferenceWindow(
                    pose=ref_pose[j][:H], v_r=ref_v_r[j][:H], v_l=ref_v_l[j][:H]
                )
                out.results[j] = c.step(Observation(ks[j], ts[j], poses[j], slips[j], window))
            except Exception as e:  # noqa: BLE001 - reported per robot by the caller
                out.results[j] = e
        return out
