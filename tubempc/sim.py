"""The closed loop in one process: plant with slip, controller, reference; and its record.

The public door to the robot's in-process run (its pieces live in the robot's kind,
:mod:`tubempc.kinds.robot`): :class:`Plant` is the same simulator the plant service runs
behind Zenoh, and :func:`run_loop` runs a controller against it through the loop the services
run (:class:`tubempc.loop.lockstep.Lockstep`), so an in-process run and a distributed
lockstep run of the same scenario and seed produce the same commands.

Per step ``k = 0 .. T-2`` (``T`` reference samples):

1. the plant reports its measured pose (true pose + Gaussian noise of ``noise.state_std``) and
   measured slip (true slip + noise of ``slip.measurement_noise_std``);
2. the controller answers with the requested track set-points ``V`` (it sees the reference window
   ``k .. k+N``);
3. the plant clips ``V`` to ``[-v_max, v_max]`` and integrates the nonlinear kinematics over
   ``Ts`` with the true slip (RK4 sub-steps).
"""

from __future__ import annotations

from .kinds.robot.plant import Plant
from .kinds.robot.run import SimResult, run_loop, simulate

__all__ = ["Plant", "SimResult", "simulate", "run_loop"]
