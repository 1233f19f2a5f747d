"""The controller's path for a fleet's burst in one process, stage by stage: ``tubempc bench
--burst M``.

What a fleet controller process does with one synchronous tick of ``M`` robots, without the
network: the states' payload bytes (as the plant encodes them) are decoded, admitted and
planned by a :class:`tubempc.loop.ControllerSession`, stepped by a
:class:`tubempc.controllers.fleet.FleetStepper`, and every answer is turned into the bytes of
its ``Command`` and ``Diagnostics``. The service's one path (``take``, ``plan``, ``Batch.step``,
``answer``, ``encode``), three ways on the same bursts, interleaved burst by burst in one
process, each with its own controllers (same start, same states):

- ``alone``: every robot stepped on its own (``FleetStepper(min_batch=∞)``: what a batch of one
  does, and the service with ``--min-batch 0``);
- ``batched``: the robots stepped as one batch (one tube computation and one stacked QP,
  answered in columns);
- ``batched_diag_1_in_10``: batched, with diagnostics decimated (``diag_every=10``).

CPU time (``time.process_time``) per state of each stage, and of the PIQP solves alone (the
solver's floor); ratios alone / batched. The garbage collector runs (untimed) before each
path, so that none pays for the garbage of the one before. The largest difference of the
set-points alone and batched is ``max_dV`` (one QP against a stacked one: the solver's
tolerance, ~1e-9), and ``same_commands`` counts the commands of the two batched ways whose
bytes agree outside the two fields that are times (``stamp_ns``, ``step_time_ms``: the same
stacked solutions, all expected). On the batched path's last tick (its states, commands and
diagnostics), ``floors`` sets each of our stages beside the libraries' own cost per message
(:func:`tubempc.bench.floors.measure_floors`). No threshold is asserted: the numbers are judged in
``docs/performance-network.md``.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import time

import numpy as np

from .. import mpc
from ..controllers import make_controller
from ..controllers.fleet import FleetStepper
from ..kinds.robot import RobotSpec
from ..loop import ControllerSession, ControllerStats
from ..robot.design import design_for
from ..scenario import build_reference, build_slip, load_scenario
from ..wire import keys
from ..wire import messages as m
from .floors import format_floors, measure_floors

__all__ = ["run_burst_bench", "format_burst_table", "fleet_ticks", "STAGES", "SyntheticFleet"]

STAGES = ("decode", "plan", "step", "encode")


class SyntheticFleet:
    """Synthetic states of a fleet: the reference at each robot's own step ``k`` plus noise,
    so the MPC sees a realistic tracking error and does its full online work (this bench's
    bursts and the network benchmark's plant, ``services.netbench``).

    Robot ``index`` starts at a step of its own (spread over the reference) and advances by
    one per state; :meth:`restart` starts the steps afresh (a new set of controllers), the
    sequence numbers go on."""

    NOISE = np.array([0.01, 0.01, math.radians(0.5)])  # m, m, rad

    def __init__(self, scenario, seed: int = 7):

        self.ref = build_reference(scenario)
        self.slip = build_slip(scenario, len(self.ref))
        self.Ts = float(scenario.robot.Ts)
        self.rng = np.random.default_rng(seed)
        self.k: dict[str, int] = {}
        self.seq: dict[str, int] = {}
        self.spread = max(1, len(self.ref) // 2)

    def restart(self) -> None:
        self.k.clear()

    def state(self, robot: str, index: int):
        """The next :class:`~tubempc.wire.messages.State` of ``robot`` (``index``: its place
        in the fleet, which sets its first step)."""

        k = self.k.get(robot)
        k = (index * 37) % self.spread if k is None else k + 1
        self.k[robot] = k
        seq = self.seq.get(robot, 0)
        self.seq[robot] = seq + 1
        i = min(k, len(self.ref) - 1)
        pose = self.ref.pose[i] + self.rng.normal(0.0, 1.0, 3) * self.NOISE
        slip = np.clip(self.slip.at(k) + self.rng.normal(0.0, 0.005, 2), 0.0, 0.999)
        return m.State(
            robot=robot,
            seq=seq,
            stamp_ns=time.time_ns(),
            k=k,
            t=k * self.Ts,
            pose=pose,
            slip_measured=slip,
            V_applied=np.array([self.ref.v_r[i], self.ref.v_l[i]]),
            status="ok",
        )


class _Plant:
    """The payload bytes of ``M`` robots' states, a burst at a time, as the network
    benchmark's synthetic plant makes and encodes them."""

    def __init__(self, scenario, M: int, seed: int):
        self.fleet = SyntheticFleet(scenario, seed)
        self.robots = [f"r{j}" for j in range(M)]

    def burst(self) -> list[tuple[str, bytes]]:

        return [(keys.state(r), m.encode(self.fleet.state(r, j)))
                for j, r in enumerate(self.robots)]  # fmt: skip


class _Path:
    """One controller process's session and stepper (its own controllers)."""

    def __init__(self, scenario, artefact, robots, *, batched: bool, diag_every: int = 1):

        ready = {r: make_controller("online", scenario, artefact) for r in robots}
        self.stepper = FleetStepper(min_batch=4 if batched else 1 << 30)
        self.stepper.prepare(list(ready.values()))
        self.diag_every = diag_every
        self.stats = ControllerStats(design_hash=artefact.content_hash)
        self.sess = ControllerSession(
            RobotSpec(scenario),
            lambda: make_controller("online", scenario, artefact),
            self.stats,
            ready_made=ready,
        )
        self.t = dict.fromkeys(STAGES, 0.0)
        self.states = 0
        self.last_tick: list[tuple[str, bytes]] = []
        """The last burst's messages as they travel, ``(key, bytes)``: its states, then its
        commands and diagnostics."""

    def serve(self, items) -> dict:
        """One burst down the service's path; the commands' bytes by robot."""

        s, clock = self.sess, time.process_time
        t0 = clock()
        newest: dict = {}
        for key, payload in items:
            s.take(key, payload, newest)
        t1 = clock()
        batch = s.plan(newest)
        t2 = clock()
        answers = batch.step(self.stepper)
        t3 = clock()
        cmds, diags, _ = s.answer(batch, answers, time.time_ns(), diag_every=self.diag_every)
        out = {r: m.encode(c) for r, c in cmds}
        diag_bytes = [(r, m.encode(d)) for r, d in diags]
        t4 = clock()
        self._add((t1 - t0, t2 - t1, t3 - t2, t4 - t3), len(items))
        self.last_tick = [*items, *((keys.cmd(r), b) for r, b in out.items()),
                          *((keys.diag(r), b) for r, b in diag_bytes)]  # fmt: skip
        return out

    def _add(self, dts, n: int) -> None:
        for stage, dt in zip(STAGES, dts):
            self.t[stage] += dt
        self.states += n

    def per_state_ms(self) -> dict:
        n = max(1, self.states)
        out = {k: round(v * 1e3 / n, 4) for k, v in self.t.items()}
        out["total"] = round(sum(self.t.values()) * 1e3 / n, 4)
        return out


def fleet_ticks(scenario, artefact, robots: int, ticks: int, seed: int = 7) -> list[list]:
    """``ticks`` synchronous ticks of ``robots`` robots as they travel: each a list of ``(key,
    bytes)``, the states as the plant encodes them, then the batched controller's commands
    and diagnostics (the traffic a recorder of a fleet takes in)."""
    plant = _Plant(scenario, robots, seed)
    path = _Path(scenario, artefact, plant.robots, batched=True)
    out = []
    for _ in range(ticks):
        path.serve(plant.burst())
        out.append(path.last_tick)
    return out


def _piqp_solve_time():
    """A counter of the CPU time spent inside PIQP's ``solve`` (installed on the batch
    stacks' solver class for the run)."""

    spent = [0.0]
    cls = mpc._piqp().SparseSolver
    orig = cls.solve

    def timed(self, *a, **kw):
        t0 = time.process_time()
        try:
            return orig(self, *a, **kw)
        finally:
            spent[0] += time.process_time() - t0

    return cls, orig, timed, spent


def run_burst_bench(robots: int = 500, bursts: int = 10, seed: int = 7) -> dict:
    """Profile the controller's handling of ``bursts`` synchronous ticks of ``robots``
    robots, alone against batched (module docstring). Two warm-up bursts first
    (the solvers' first solves)."""

    base = load_scenario("challenging")
    scenario = dataclasses.replace(
        base, trajectory=dataclasses.replace(base.trajectory, distance_m=700.0)
    )
    artefact, _ = design_for(scenario)
    plant = _Plant(scenario, robots, seed)
    names = plant.robots
    paths = {
        "alone": _Path(scenario, artefact, names, batched=False),
        "batched": _Path(scenario, artefact, names, batched=True),
        "batched_diag_1_in_10": _Path(scenario, artefact, names, batched=True, diag_every=10),
    }
    cls, orig, timed, spent = _piqp_solve_time()
    piqp_s = dict.fromkeys(paths, 0.0)
    max_dV, same, compared = 0.0, 0, 0
    try:
        cls.solve = timed
        for b in range(bursts + 2):
            items = plant.burst()
            if b == 2:  # warm-up over: count from here
                for p in paths.values():
                    p.t = dict.fromkeys(STAGES, 0.0)
                    p.states = 0
                piqp_s = dict.fromkeys(paths, 0.0)
            got = {}
            for name, p in paths.items():
                gc.collect()  # (untimed: no path pays for the garbage of the one before)
                spent[0] = 0.0
                got[name] = p.serve(items)
                piqp_s[name] += spent[0]
            for r, payload in got["batched"].items():
                alone, other = got["alone"].get(r), got["batched_diag_1_in_10"].get(r)
                a = m.decode(payload, m.Command)
                if alone is not None:
                    max_dV = max(max_dV, float(np.max(np.abs(a.V - m.decode(alone, m.Command).V))))
                if other is None:
                    continue
                c = m.decode(other, m.Command)
                compared += 1
                c2 = m.replace(c, stamp_ns=a.stamp_ns, step_time_ms=a.step_time_ms)
                same += m.encode(c2) == m.encode(a)
    finally:
        cls.solve = orig
    out: dict = {"robots": robots, "bursts": bursts, "per_state_ms": {}}
    for name, p in paths.items():
        d = p.per_state_ms()
        d["piqp_solve"] = round(piqp_s[name] * 1e3 / max(1, p.states), 4)
        out["per_state_ms"][name] = d
    base_d, new_d = out["per_state_ms"]["alone"], out["per_state_ms"]["batched"]
    out["ratio_alone_vs_batched"] = {
        k: round(base_d[k] / new_d[k], 2) if new_d[k] > 0 else None for k in (*STAGES, "total")
    }
    out["max_dV"] = max_dV
    out["same_commands"] = f"{same}/{compared}"
    out["floors"] = measure_floors(paths["batched"].last_tick)
    return out


def format_burst_table(result: dict) -> str:
    """A Markdown table of :func:`run_burst_bench`'s result."""
    cols = (*STAGES, "total", "piqp_solve")
    lines = [
        f"Controller CPU per state [ms], one synchronous burst of {result['robots']} robots "
        f"({result['bursts']} bursts, in process)",
        "",
        "| path | " + " | ".join(cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for name, d in result["per_state_ms"].items():
        lines.append(f"| {name} | " + " | ".join(f"{d[c]:.4f}" for c in cols) + " |")
    r = result["ratio_alone_vs_batched"]
    lines.append(
        "| ratio alone / batched | "
        + " | ".join("—" if r.get(c) is None else f"{r[c]:.2f}" for c in cols)
        + " |"
    )
    lines.append("")
    lines.append(f"max |ΔV| {result['max_dV']:.3g}; same commands {result['same_commands']}")
    if "floors" in result:
        lines += ["", format_floors(result["floors"])]
    return "\n".join(lines)
