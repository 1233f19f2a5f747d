"""The benchmarks behind ``tubempc bench``: the online step against the polytopic routes.

A package by job: :mod:`~tubempc.bench.core` (the scenario, its data, the online step, our
tube, the design, the fleet, :func:`run_bench`), :mod:`~tubempc.bench.peers` (polytopes,
ampyc, qhull), :mod:`~tubempc.bench.qp` (the QP solvers), :mod:`~tubempc.bench.table`,
:mod:`~tubempc.bench.burst` (a controller serving a synchronous burst, ``--burst M``),
:mod:`~tubempc.bench.floors` (what the libraries under the wire cost per message, beside our
stages) and :mod:`~tubempc.bench.network` (the network benchmark's arithmetic: percentiles,
CPU per state, the fleet that fits; ``services/netbench.py`` measures).

Everything is measured in one process and one run, on the robot's matrices (``A_k`` over 𝒜 from
random reference velocities in Γ and slip estimates in the design range, the box ``W``, the state
box ``E``, the designed ``Ω``, and ``U_k`` from :mod:`tubempc.robot.inputs` with its 4 normals):

1. ``online_step_ms``: :meth:`tubempc.tube_mpc.OnlineTubeMPC.step` (gain (23), tube (24),
   tightening (26), (27), (31), QP (28)-(31)), warm (the first solve is excluded), in closed loop
   with the error system and disturbances in ``W``; median and p99 per horizon.
2. ``tube_ms``: gains + reachable sets + tightened and terminal offsets alone.
3. ``polytope_ms`` / ``tube_ratio_vs_polytope``: the same tube built as the paper did with MPT,
   with explicit polytopes (:class:`tubempc.sets.Polytope`: ``R_{i+1} = A_cl R_i ⊕ W``, then
   ``X ⊖ R_i``, ``U_i ⊖ K_i R_i``, ``Ω ⊖ R_N``), under a time budget per horizon; once one
   horizon exceeds it the larger ones are recorded as ``"skipped"`` (absent from the ratios).
4. ``hull_ms`` / ``tube_ratio_vs_hull``: the fastest polytopic route we can write: vertex sums,
   pruned to the hull with qhull at every step, then support values in the constraint rows.
4b. ``peer_ms`` / ``tube_ratio_vs_peer`` / ``peer_max_diff``: a peer library's tube, ampyc's
   (``compute_drs`` + Pontryagin differences, its constraint-tightening robust MPC), for the
   time-invariant case it handles (``A`` the centre of 𝒜), against ours on the same data;
   ``peer_ms == "not installed"`` without ampyc; same budget and skipping as the polytopic route.
5. ``qp_ms`` and ratios: PIQP sparse (what the controller uses) against PIQP condensed, OSQP and
   Clarabel on the same QPs (set up once and updated in place), with the largest difference of
   their solutions (``qp_max_diff``; the run fails if any exceeds 1e-4).
6. ``fleet_step_us``: per-robot µs of stepping ``M`` robots' online controllers one by one
   against one batch (:func:`tubempc.controllers.robot.step_online_batch`: one tube
   computation and one block-diagonal QP), at N = 3 and 10, with the ratio and ``max_dV``,
   the largest difference of their commands.
7. ``design_ms``: the offline LMI (18) and the terminal set Ω (25).
8. ``machine``: read at run time.

Ratios are always ``other / ours`` measured in the same run, so they survive a noisy machine
better than the absolute times. All times are medians over repetitions unless marked p99.
"""

from .core import QP_AGREEMENT_TOL, bench_scenario, machine_info, run_bench
from .table import format_table

__all__ = ["bench_scenario", "run_bench", "format_table", "machine_info", "QP_AGREEMENT_TOL"]
