"""Network benchmarks of ``tubempc bench`` (issue 7, items 4 and 5): the control loop over Zenoh.

Everything runs on 127.0.0.1, with the real services as separate processes (``tubempc
controller``, ``tubempc recorder``) and this process standing in for the plant.

4. **Loop latency** (:func:`measure_loop`): a light "plant" publishes a ``State`` of robot
   ``r0`` (a pose on the scenario's reference plus noise, so the online tube MPC does its full
   work) and times the arrival of the ``Command`` answering it; the next state follows
   ``gap_s`` after the answer. Two topologies:

   - ``router``: a router-mode session in this process (the embedded router, as ``tubempc demo``
     runs it) and the plant as a client session beside it, so a state goes plant → router →
     controller and the command comes back the same way, exactly as in the demo;
   - ``peer``: the plant is a peer listening on its own endpoint, the controller (and the
     recorder) peers connecting to it directly: no router.

   Each with and without ``tubempc recorder`` subscribed to ``tubempc/**``. Beside the loop,
   the raw transport round trip of the same topology (64 B ping-pong with an echo process,
   REAL_TIME / DROP, the QoS of ``state``) is the baseline, and the controller's own
   compute time (``Command.step_time_ms``) is reported, so ``loop - step`` is what the bus and
   the services' Python cost.
5. **Fleet** (:func:`measure_fleet`): a synthetic plant publishes the states of ``M`` robots
   at every tick of ``Ts`` (realtime) through the embedded router; ``P`` controller processes
   share the fleet by key expression (robot ``j`` is ``p<j mod P>r<j>``, process ``i`` serves
   ``--fleet-prefix p<i>r``, its robots known in advance; ``fleet_intake="robots"``:
   ``--robots`` round robin with a subscription per robot, as the launcher splits it). The
   latency of each robot's loop is measured from its own state's publication to its command's
   arrival; a command that does not come counts as infinitely late. ``M`` is ramped (doubling,
   then bisection between the last size that met the criterion and the first that did not);
   the criterion is the p99 under 10 % of ``Ts``. Reported for ``P`` = 1, 2, 4, for each case
   of :data:`FLEET_CASES`: the timing of the robots' sampling instants (``synchronous``: every
   state at the tick, one burst, the worst case; ``phased``: robot ``j`` of ``M`` at
   ``j·Ts/M``, as robots with clocks of their own sample) and whether the recorder runs. The
   headline is ``synchronous`` with the recorder.

Percentiles are nearest-rank (a missing command, +inf, ranks last). No wall-clock threshold is
asserted anywhere: the numbers are reported, and judged in ``docs/performance-network.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from importlib import metadata
from pathlib import Path

import numpy as np

from tubempc.analysis.load import load
from tubempc.artefact import save, to_bytes
from tubempc.bench import machine_info
from tubempc.bench.burst import SyntheticFleet, fleet_ticks
from tubempc.bench.core import step_in_process
from tubempc.bench.network import (
    cpu_per_state,
    format_network_table,
    latency_summary,
    rank,
    throughput,
    toml_value,
)
from tubempc.loop.intake import QUEUE_MAX_BYTES, Intake
from tubempc.robot.design import design_for
from tubempc.scenario import load_scenario
from tubempc.wire import keys
from tubempc.wire import messages as m
from tubempc.wire import recording as rec

from . import bus
from .common import ServiceProcess, wait_for_services
from .launcher import free_port, service_argv

__all__ = [
    "NetBenchOptions",
    "run_network_bench",
    "format_network_table",
    "measure_ping",
    "measure_loop",
    "measure_fleet",
]

PING_KEY = "tubempc/netbench/ping"
PONG_KEY = "tubempc/netbench/pong"
PING_BYTES = 64
ECHO_SERVICE = "netbench-echo"
SINK_SERVICE = "netbench-sink"
BENCH_DISTANCE_M = 700.0
"""Length of the benchmark's reference (the shipped 70 m run has only 276 steps)."""


FLEET_CASES: dict[str, tuple[str, bool]] = {
    "synchronous": ("synchronous", True),
    "phased": ("phased", True),
    "synchronous-no-recorder": ("synchronous", False),
    "phased-no-recorder": ("phased", False),
}
"""Fleet case name → (timing of the robots' sampling instants, recorder running)."""


@dataclasses.dataclass(frozen=True)
class NetBenchOptions:
    """Counts and bounds of one network benchmark run (``quick`` and the tests lower them).

    pings, loops : round trips per case (ping-pong; state → command of one robot).
    gap_s : pause after each answer before the next request.
    fleet_sizes : robot counts of the ramp (doubling); ``refine`` bisection steps follow.
    fleet_processes : controller process counts to measure.
    fleet_periods : measured periods per point (``fleet_warmup`` more at most, until every robot
        has been answered once: the controllers build a robot's MPC at its first state).
    fleet_cases : the fleet cases to measure (:data:`FLEET_CASES`), the first one the headline:
        how the robots' sampling instants lie in a period — ``synchronous`` (all at the tick,
        one burst: the worst case) or ``phased`` (robot ``j`` of ``M`` at ``j·Ts/M``: robots
        with clocks of their own) — and whether the recorder runs (the deployment has one).
    time_budget_s : a ramp stops starting new points once the run is this old.
    fleet_controller_args : more arguments of the fleet's controller processes (e.g.
        ``("--diag-every", "10")``).
    floor_robots, floor_ticks, floor_rounds : the recorder against its floor
        (:func:`measure_recorder_floor`): ticks of that many robots, the recorder and the sink
        alternated that many rounds (0: not measured).
    fleet_intake : how a fleet's controller process subscribes to its robots: ``robots`` (one
        subscription per robot, a Zenoh callback per state: what an access control binding
        a controller to its robots allows) or ``prefix`` (robot ``j`` of ``P`` processes is
        ``p<j mod P>r<j>``, each process serves ``--fleet-prefix p<i>r``: one subscription,
        its states queued by Zenoh; the default: measured the faster, see
        ``docs/performance-network.md``).
    """

    scenario: str = "challenging"
    pings: int = 2000
    loops: int = 1000
    gap_s: float = 0.002
    fleet_sizes: tuple[int, ...] = (25, 50, 100, 200, 400, 800)
    fleet_processes: tuple[int, ...] = (1, 2, 4)
    fleet_periods: int = 20
    fleet_warmup: int = 8
    refine: int = 3
    fleet_cases: tuple[str, ...] = ("synchronous", "phased", "phased-no-recorder")
    latency_fraction: float = 0.10
    time_budget_s: float = 900.0
    start_timeout_s: float = 60.0
    fleet_controller_args: tuple[str, ...] = ()
    fleet_intake: str = "prefix"
    floor_robots: int = 100
    floor_ticks: int = 20
    floor_rounds: int = 2

    def __post_init__(self):
        if self.fleet_intake not in ("robots", "prefix"):
            raise ValueError(f"fleet_intake must be 'robots' or 'prefix': {self.fleet_intake!r}")

    @classmethod
    def for_mode(cls, quick: bool) -> NetBenchOptions:
        if not quick:
            return cls()
        return cls(
            pings=300,
            loops=200,
            fleet_sizes=(25, 50, 100, 200),
            fleet_processes=(1, 2),
            fleet_periods=8,
            fleet_warmup=6,
            refine=1,
            time_budget_s=300.0,
        )


class _Child(ServiceProcess):
    """A service process started by the benchmark (:class:`services.common.ServiceProcess`)."""


class _Topology:
    """The bench's sessions and the arguments that connect a child process to them.

    ``router``: an embedded router session listening on 127.0.0.1 and the plant as a client of
    it (what ``tubempc demo`` does). ``peer``: the plant is a peer listening on 127.0.0.1; each
    child is a peer that listens on its own 127.0.0.1 port and connects to the plant.
    """

    def __init__(self, kind: str, stack: contextlib.ExitStack):
        if kind not in ("router", "peer"):
            raise ValueError(f"topology must be router or peer, got {kind!r}")
        self.kind = kind
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        if kind == "router":
            stack.enter_context(bus.open_session(bus.make_config("router", listen=[self.endpoint])))
            conf = bus.make_config("client", connect=[self.endpoint])
        else:
            conf = bus.make_config("peer", listen=[self.endpoint])
        self.session = stack.enter_context(bus.open_session(conf))

    def child_args(self) -> list[str]:
        if self.kind == "router":
            return ["--connect", self.endpoint]
        own = f"tcp/127.0.0.1:{free_port()}"
        return ["--mode", "peer", "--connect", self.endpoint, "--listen", own]

    def wait_for(self, names: list[str], timeout_s: float, children: list[_Child]) -> None:
        missing = wait_for_services(self.session, names, timeout_s)
        if missing:
            dead = {c.name: c.tail() for c in children if not c.alive()}
            raise TimeoutError(f"netbench: {sorted(missing)} not seen within {timeout_s} s {dead}")


PACE_S = 0.004
"""The idle time between two steps of the paced in-process step: about what the service sits
idle between two states of the loop (the loop's latency, ~2 ms, and its gap)."""


# --------------------------------------------------------------------------- the plant's inbox
def _inbox() -> Intake:
    """Where the benchmark's plant receives: the one intake, each sample with its arrival
    time (``time.time_ns``, the clock every send below is stamped with) and its raw bytes,
    decoded later, outside the measured path; bounded in bytes only (the commands of a
    measured period must all be kept)."""
    return Intake(0, queue_max_bytes=QUEUE_MAX_BYTES, key_max_bytes=0)


# --------------------------------------------------------------------------- 4: ping-pong
def measure_ping(session, n: int, gap_s: float, deadline: float) -> dict:
    """64 B round trips to the echo process: ``{p50, p99, max, n, lost}`` [ms]."""
    pub = bus.declare_publisher(session, PING_KEY, qos="state")
    inbox = _inbox()
    sub = bus.subscribe(session, PONG_KEY, inbox)
    rtt: list[float] = []
    lost = 0
    try:
        # warm up until the echo answers (subscriptions propagate asynchronously)
        for i in range(200):
            bus.put_bytes(pub, i.to_bytes(8, "little") + bytes(PING_BYTES - 8))
            if inbox.take(0.05):
                break
        time.sleep(0.05)
        inbox.take()
        for i in range(n):
            if time.monotonic() > deadline:
                break
            seq = (1 << 32) + i
            payload = seq.to_bytes(8, "little") + bytes(PING_BYTES - 8)
            t0 = time.time_ns()
            bus.put_bytes(pub, payload)
            got = None
            wait_until = time.monotonic() + 0.5
            while got is None and time.monotonic() < wait_until:
                for _, data, _, t, _ in inbox.take(0.05):
                    if int.from_bytes(data[:8], "little") == seq:
                        got = t
            if got is None:
                lost += 1
            else:
                rtt.append((got - t0) * 1e-6)
            time.sleep(gap_s)
    finally:
        bus.close(sub, pub)
    return latency_summary(rtt, lost=lost)


# --------------------------------------------------------------------------- 4: the loop
def measure_loop(
    session, fleet: SyntheticFleet, robot: str, n: int, gap_s: float, deadline: float
) -> dict:
    """State of ``robot`` published → its command received, ``n`` times, one at a time.

    Returns ``{"loop_ms", "step_ms", "loop_minus_step_ms"}`` summaries.
    """
    pub = bus.state_publisher(session, robot)
    inbox = _inbox()
    sub = bus.subscribe(session, keys.cmd(robot), inbox)
    loop: list[float] = []
    step: list[float] = []
    lost = 0

    def exchange(timeout_s: float) -> tuple[float, float] | None:
        st = fleet.state(robot, 0)
        payload = m.encode(st)
        t0 = time.time_ns()
        bus.put_bytes(pub, payload)
        wait_until = time.monotonic() + timeout_s
        while time.monotonic() < wait_until:
            for _, data, _, t, _ in inbox.take(0.05):
                cmd = m.decode(data, m.Command)
                if cmd.k == st.k:
                    return (t - t0) * 1e-6, float(cmd.step_time_ms)
        return None

    try:
        for _ in range(100):  # warm up: the first answer builds the robot's MPC
            if exchange(0.2) is not None:
                break
        for _ in range(5):
            exchange(1.0)
        for _ in range(n):
            if time.monotonic() > deadline:
                break
            got = exchange(1.0)
            if got is None:
                lost += 1
            else:
                loop.append(got[0])
                step.append(got[1])
            time.sleep(gap_s)
    finally:
        bus.close(sub, pub)
    diff = np.asarray(loop) - np.asarray(step)
    return {
        "loop_ms": latency_summary(loop, lost=lost),
        "step_ms": latency_summary(step),
        "loop_minus_step_ms": latency_summary(diff),
    }


def measure_step_in_process(scenario, artefact, fleet: SyntheticFleet, n: int,
                            pause_s: float) -> dict:  # fmt: skip
    """The step the service reports, of the same controller in this process
    (:func:`tubempc.bench.core.step_in_process`: ``tight``, ``paced`` and the ``core``'s on the
    same states), as ``{name: summary}`` [ms]."""
    times = step_in_process(scenario, artefact, fleet, n, pause_s)
    fleet.restart()
    return {k: latency_summary(v) for k, v in times.items()}


# --------------------------------------------------------------------------- 5: the fleet
def _fleet_point(
    session,
    fleet: SyntheticFleet,
    pubs: dict,
    inbox: Intake,
    robots: list[str],
    opt: NetBenchOptions,
    snap: Callable[[], dict] | None = None,
    timing: str = "synchronous",
) -> dict:
    """One fleet size: warm-up periods (until one period is answered in full, at most
    ``fleet_warmup``), then ``fleet_periods`` measured periods at ``Ts``. ``snap()`` gives the
    CPU times of the processes involved, read around the measured periods. ``timing``: every
    state at the tick (``"synchronous"``), or robot ``j`` at ``j·Ts/M`` after it
    (``"phased"``)."""
    if timing not in ("synchronous", "phased"):
        raise ValueError(f"timing must be 'synchronous' or 'phased', not {timing!r}")
    phased = timing == "phased"
    Ts = fleet.Ts
    limit_ms = opt.latency_fraction * Ts * 1e3
    sent: dict[tuple[str, int], int] = {}
    tick_of: dict[tuple[str, int], int] = {}
    arrived: dict[tuple[str, int], tuple[int, float]] = {}
    burst_ms: list[float] = []
    measured: list[tuple[str, int]] = []

    def collect() -> None:
        for _key, data, _, t, _ in inbox.take():
            try:
                cmd = m.decode(data, m.Command)
            except m.MessageError:
                continue
            arrived.setdefault((cmd.robot, cmd.k), (t, float(cmd.step_time_ms)))

    inbox.take()
    payloads = [(r, fleet.state(r, i)) for i, r in enumerate(robots)]
    next_tick = time.monotonic() + 0.05
    warm, period, measuring = 0, 0, False
    cpu0 = None
    last_put = next_tick
    while period < opt.fleet_periods:
        time.sleep(max(0.0, next_tick - time.monotonic()))
        if measuring and cpu0 is None and snap is not None:
            cpu0 = (time.monotonic(), snap())
        t_tick = time.time_ns()
        batch = []
        slot = Ts / len(robots)
        for j, (r, st) in enumerate(payloads):
            if phased:
                time.sleep(max(0.0, next_tick + j * slot - time.monotonic()))
            data = m.encode(st)
            t = time.time_ns()
            bus.put_bytes(pubs[r], data)
            batch.append((r, st.k))
            sent[(r, st.k)] = t
            tick_of[(r, st.k)] = t if phased else t_tick
        burst_ms.append((time.time_ns() - t_tick) * 1e-6)
        last_put = time.monotonic()
        # the plant's own work (next states) after the latency window, like the plant service
        if not phased:
            time.sleep(max(0.0, next_tick + 0.5 * Ts - time.monotonic()))
        collect()
        if measuring:
            measured.extend(batch)
            period += 1
        else:
            warm += 1
            measuring = warm >= opt.fleet_warmup or all(key in arrived for key in batch)
        if period < opt.fleet_periods:  # (a state made and never sent is a seq gap)
            payloads = [(r, fleet.state(r, i)) for i, r in enumerate(robots)]
        next_tick += Ts
    # The last answers: until the next tick, and at least twice the limit after the last
    # state (phased, the last robot's state leaves Ts/M before the next tick: its command
    # would be counted missed while still on its way).
    time.sleep(max(0.0, next_tick - time.monotonic(), last_put + 2e-3 * limit_ms
                   - time.monotonic()))  # fmt: skip
    collect()
    cpu = {}
    if cpu0 is not None and snap is not None:
        cpu = cpu_per_state(cpu0[1], snap(), time.monotonic() - cpu0[0], len(measured))
    lat, from_tick, steps = [], [], []
    missed = 0
    for key in measured:
        got = arrived.get(key)
        if got is None:
            missed += 1
            lat.append(math.inf)
            from_tick.append(math.inf)
            continue
        lat.append((got[0] - sent[key]) * 1e-6)
        from_tick.append((got[0] - tick_of[key]) * 1e-6)
        steps.append(got[1])
    p99 = rank(lat, 99)
    return {
        "robots": len(robots),
        "timing": timing,
        "latency_ms": latency_summary(lat),
        "from_tick_ms": latency_summary(from_tick),
        "step_ms": latency_summary(steps),
        "burst_publish_ms": latency_summary(burst_ms),
        "missed": missed,
        "samples": len(measured),
        "warmup_periods": warm,
        "states_published": len(sent),
        "cpu_ms_per_state": cpu,
        "ok": bool(p99 <= limit_ms),
    }


def _cpu_s(pid: int) -> float | None:
    """CPU time (user + system) of process ``pid`` so far [s], from ``/proc`` (Linux)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _cpu_exact_s(pid: int) -> float | None:
    """CPU time of process ``pid`` so far [s] to the ns, every thread's (those that ended
    too): its process CPU-time clock, the clock ``clock_getcpuclockid(3)`` names (Linux:
    ``((~pid) << 3) | 2``, the scheduler's account of the whole thread group), or
    :func:`_cpu_s` (10 ms ticks) where it cannot be read."""
    try:
        return time.clock_gettime(((~pid) << 3) | 2)
    except (OSError, OverflowError, ValueError):  # (gone, or no such clock here)
        return _cpu_s(pid)


def _cpu_snapshot(pids: dict[str, list[int]]) -> dict[str, float | None]:
    """CPU seconds of each group of processes, to the ns (:func:`_cpu_exact_s`); ``bench``
    is this process (the plant, the embedded router and the measurement)."""
    out: dict[str, float | None] = {"bench": time.process_time()}
    for group, ids in pids.items():
        vals = [_cpu_exact_s(i) for i in ids]
        out[group] = None if any(v is None for v in vals) else sum(vals)
    return out


def measure_fleet(
    topo: _Topology,
    fleet: SyntheticFleet,
    processes: int,
    ctrl_argv: Callable[..., list[str]],
    log_dir: Path,
    opt: NetBenchOptions,
    t_start: float,
    progress: Callable[[str], None],
    recorder_pid: int | None = None,
    timing: str = "synchronous",
) -> dict:
    """Ramp the fleet served by ``processes`` controller processes; see the module docstring."""
    sizes = sorted({int(s) for s in opt.fleet_sizes if s > 0})
    by_prefix = opt.fleet_intake == "prefix"
    names = [f"p{j % processes}r{j}" if by_prefix else f"r{j}" for j in range(max(sizes))]
    fleet.restart()
    children: list[_Child] = []
    inbox = _inbox()
    session = topo.session
    sub = bus.subscribe(session, keys.all_cmds(), inbox)
    pubs = {r: bus.state_publisher(session, r) for r in names}
    points: list[dict] = []
    try:
        ctl_names = []
        for i in range(processes):
            mine = names[i::processes]
            name = f"nbfleet{processes}x{i}"
            argv = ctrl_argv(name, mine, f"p{i}r" if by_prefix else None)
            argv += list(opt.fleet_controller_args)
            children.append(_Child(name, argv, log_dir))
            ctl_names.append(name)
        topo.wait_for(ctl_names, opt.start_timeout_s, children)

        def run(M: int) -> dict:
            progress(f"fleet ({timing}): {processes} controller process(es), {M} robots")
            pids = {"controllers": [c.proc.pid for c in children]}
            if recorder_pid is not None:
                pids["recorder"] = [recorder_pid]
            point = _fleet_point(
                session, fleet, pubs, inbox, names[:M], opt, lambda: _cpu_snapshot(pids), timing
            )
            point["controllers_alive"] = all(c.alive() for c in children)
            points.append(point)
            time.sleep(fleet.Ts)  # let a saturated controller drain
            return point

        def in_budget() -> bool:
            return time.monotonic() - t_start < opt.time_budget_s

        good, bad = 0, None
        for M in sizes:
            if not in_budget():
                break
            if run(M)["ok"]:
                good = M
            else:
                bad = M
                break
        for _ in range(opt.refine if bad is not None else 0):
            mid = (good + bad) // 2
            if mid <= good or mid >= bad or not in_budget():
                break
            if run(mid)["ok"]:
                good = mid
            else:
                bad = mid
    finally:
        for c in children:
            c.stop()
        bus.close(sub, *pubs.values())
    return {
        "max_robots": good,
        "first_failing": bad,
        "bounded_by_ramp": bad is None,
        "points": sorted(points, key=lambda p: p["robots"]),
    }


# --------------------------------------------------------------------------- set-up
def _bench_scenario(opt: NetBenchOptions, work: Path):
    """The scenario with a long reference, written to TOML for the controller processes
    (the design problem, hence the artefact, does not depend on the reference's length)."""
    base = load_scenario(opt.scenario)
    scenario = dataclasses.replace(
        base, trajectory=dataclasses.replace(base.trajectory, distance_m=BENCH_DISTANCE_M)
    )
    lines = []
    for section, values in scenario.to_dict().items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in values.items()]
    path = work / "netbench.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    loaded = load_scenario(path)
    return loaded, path


def _machine() -> dict:
    """The core benchmark's machine facts plus the network stack's versions."""
    info = machine_info()
    for dist in ("eclipse-zenoh", "msgpack"):
        try:
            info[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:  # pragma: no cover
            pass
    return info


def _recorder_view(path: Path) -> dict | None:
    """State stamp → command log time at the recorder (``RobotLog.loop_latency_ms``), r0."""
    if not path.exists():
        return None

    try:
        run = load(path)
    except Exception:  # noqa: BLE001 - a cross-check must not lose the measured numbers
        return None
    robot = run.robots.get("r0")
    if robot is None:
        return None
    return latency_summary(robot.loop_latency_ms())


def _recorder_stats(path: Path) -> dict | None:
    stats = path.with_name(f"{path.stem}.stats.json")
    if not stats.exists():
        return None
    s = json.loads(stats.read_text())
    out = {k: s.get(k) for k in ("received", "dropped", "written", "invalid")}
    gaps = s.get("seq_gaps") or {}
    # samples lost before reaching the recorder (DROP under a burst), per kind of key
    out["seq_gaps"] = {
        kind: sum(v for k, v in gaps.items() if k.endswith(f"/{kind}"))
        for kind in ("state", "cmd", "diag")
    }
    return out


def _controller_argv(
    topo: _Topology,
    scenario_path: Path,
    art_path: Path,
    name: str,
    robots: list[str],
    prefix: str | None = None,
) -> list[str]:
    """``tubempc controller`` serving exactly ``robots`` (or the robots of ``prefix``,
    ``robots`` known in advance), connected to ``topo``."""
    shard = () if prefix is None else ("--fleet-prefix", prefix)
    return service_argv(
        "controller",
        *topo.child_args(),
        "--scenario",
        str(scenario_path),
        "--artefact",
        str(art_path),
        "--robots",
        ",".join(robots),
        *shard,
        "--name",
        name,
    )


@contextlib.contextmanager
def _started(children: list[_Child]) -> Iterator[list[_Child]]:
    try:
        yield children
    finally:
        for c in reversed(children):
            c.stop()


# --------------------------------------------------------------------------- the run
@dataclasses.dataclass
class _Run:
    """What every part of one benchmark run shares: its options, work directory and logs,
    the synthetic fleet, its start and hard deadline, and where progress goes."""

    opt: NetBenchOptions
    work: Path
    logs: Path
    fleet: SyntheticFleet
    t_start: float
    deadline: float
    say: Callable[[str], None]

    def recorder(self, topo: _Topology, name: str, path: Path) -> _Child:
        """``tubempc recorder`` writing ``path``, connected to ``topo``."""
        argv = service_argv("recorder", *topo.child_args(), "--out", str(path))
        return _Child(name, argv, self.logs)


def run_network_bench(
    quick: bool = False,
    progress: Callable[[str], None] | None = None,
    *,
    options: NetBenchOptions | None = None,
) -> dict:
    """Run items 4 and 5; returns one JSON-able dict.

    Keys: ``loop_latency_ms`` ``{p50, p99}`` (embedded router, recorder on: the headline),
    ``loop_latency`` (every case: ``loop_ms``, ``ping_ms``, ``step_ms``,
    ``loop_minus_step_ms``, the recorder's view and counts), ``fleet``
    (``robots_per_process``, ``by_processes``, ``criterion_ms``, ...), ``machine``,
    ``options``, ``wall_time_s``.
    """
    opt = options or NetBenchOptions.for_mode(quick)
    for name in opt.fleet_cases:
        if name not in FLEET_CASES:
            raise ValueError(f"unknown fleet case {name!r}: {list(FLEET_CASES)}")
    t_start = time.monotonic()
    out: dict = {"quick": bool(quick), "machine": _machine(), "options": dataclasses.asdict(opt)}
    with tempfile.TemporaryDirectory(prefix="tubempc-netbench-") as tmp:
        work = Path(tmp)
        (work / "logs").mkdir()
        scenario, scenario_path = _bench_scenario(opt, work)

        run = _Run(opt, work, work / "logs", SyntheticFleet(scenario), t_start,
                   t_start + opt.time_budget_s + 120.0,  # hard bound of every loop
                   progress or (lambda msg: None))  # fmt: skip
        run.say("design (cached if possible)")
        artefact, _ = design_for(scenario)
        art_path = work / "design.json"
        save(artefact, art_path)
        art_bytes = to_bytes(artefact)
        out["scenario"] = (
            f"{opt.scenario} (reference {BENCH_DISTANCE_M:g} m), N = {scenario.horizon}"
        )
        run.say(f"one robot's step in this process, tight and paced x{opt.loops // 2}")
        out["step_in_process_ms"] = measure_step_in_process(
            scenario, artefact, run.fleet, max(10, opt.loops // 2), PACE_S)
        cases: dict = {}
        fleet_out: dict = {}
        fleet_recs: dict = {}
        for kind in ("router", "peer"):
            with contextlib.ExitStack() as stack:
                topo = _Topology(kind, stack)
                # the design service's queryable, so controllers start at once
                stack.callback(bus.close, bus.serve(topo.session, keys.DESIGN, lambda: art_bytes))
                ctrl_argv = functools.partial(_controller_argv, topo, scenario_path, art_path)
                cases.update(_loop_cases(run, topo, ctrl_argv))
                if kind == "router":
                    fleet_out, fleet_recs = _fleet_cases(run, topo, ctrl_argv)
                    if opt.floor_rounds > 0:
                        run.say(f"the recorder against a bare subscriber, {opt.floor_ticks} "
                                f"ticks of {opt.floor_robots} robots x{opt.floor_rounds}")
                        ticks = fleet_ticks(scenario, artefact, opt.floor_robots,
                                            opt.floor_ticks)  # fmt: skip
                        try:
                            out["recorder_floor"] = measure_recorder_floor(run, topo, ticks)
                        except (TimeoutError, OSError, RuntimeError) as exc:  # the rest stands
                            out["recorder_floor"] = {"error": f"{type(exc).__name__}: {exc}"}
    head = cases["router+recorder"]["loop_ms"]
    out["loop_latency_ms"] = {"p50": head["p50"], "p99": head["p99"]}
    out["loop_latency"] = cases
    out["fleet"] = _fleet_summary(opt, run.fleet.Ts, fleet_out, fleet_recs)
    out["wall_time_s"] = round(time.monotonic() - t_start, 1)
    return out


def _loop_cases(run: _Run, topo: _Topology, ctrl_argv) -> dict:
    """Item 4 on one topology: ping-pong and one robot's loop, without and with the
    recorder (cases ``<kind>`` and ``<kind>+recorder``)."""
    opt, kind, cases = run.opt, topo.kind, {}
    run.say(f"{kind}: starting the echo and the controller")
    run.fleet.restart()
    echo = _Child(
        f"echo-{kind}",
        [sys.executable, "-m", "services.netbench", "echo", *topo.child_args()],
        run.logs,
    )
    ctl = _Child(f"controller-{kind}", ctrl_argv(f"nbctl-{kind}", ["r0"]), run.logs)
    with _started([echo, ctl]) as children:
        topo.wait_for([ECHO_SERVICE, f"nbctl-{kind}"], opt.start_timeout_s, children)
        for with_rec in (False, True):
            case = f"{kind}{'+recorder' if with_rec else ''}"
            rec_path = run.work / f"rec-{kind}.mcap"
            recs = [run.recorder(topo, f"recorder-{kind}", rec_path)] if with_rec else []
            with _started(recs):
                if recs:
                    topo.wait_for(["recorder"], opt.start_timeout_s, recs)
                    time.sleep(0.3)  # its subscription reaches every node
                run.say(f"{case}: ping-pong x{opt.pings}")
                ping = measure_ping(topo.session, opt.pings, opt.gap_s, run.deadline)
                run.say(f"{case}: loop latency x{opt.loops}")
                res = measure_loop(
                    topo.session, run.fleet, "r0", opt.loops, opt.gap_s, run.deadline
                )
            res["ping_ms"] = ping
            if with_rec:
                res["recorder"] = _recorder_stats(rec_path)
                res["recorder_view_loop_ms"] = _recorder_view(rec_path)
            cases[case] = res
    return cases


def _fleet_cases(run: _Run, topo: _Topology, ctrl_argv) -> tuple[dict, dict]:
    """Item 5: every fleet case of the options, each with its own recorder if it has one;
    returns ``(case → processes → ramp, case → recorder counts or None)``."""
    opt, fleet_out, fleet_recs = run.opt, {}, {}
    for name in opt.fleet_cases:
        timing, with_rec = FLEET_CASES[name]
        rec_path = run.work / f"rec-fleet-{name}.mcap"
        fleet_rec = [run.recorder(topo, f"recorder-fleet-{name}", rec_path)] if with_rec else []
        with _started(fleet_rec):
            if fleet_rec:
                topo.wait_for(["recorder"], opt.start_timeout_s, fleet_rec)
            fleet_out[name] = {
                str(P): measure_fleet(
                    topo,
                    run.fleet,
                    P,
                    ctrl_argv,
                    run.logs,
                    opt,
                    run.t_start,
                    run.say,
                    recorder_pid=fleet_rec[0].proc.pid if fleet_rec else None,
                    timing=timing,
                )
                for P in opt.fleet_processes
            }
        fleet_recs[name] = _recorder_stats(rec_path) if with_rec else None
    return fleet_out, fleet_recs


def _fleet_summary(opt: NetBenchOptions, Ts: float, fleet_out: dict, fleet_recs: dict) -> dict:
    """The result's ``fleet``: the headline case (the first of the options: by default the
    synchronous burst with the recorder, the worst case) and every case under ``cases``."""
    limit = opt.latency_fraction * Ts * 1e3
    by_case = {
        name: {
            "timing": FLEET_CASES[name][0],
            "recorder": FLEET_CASES[name][1],
            "robots_per_process": int(by_p.get("1", {}).get("max_robots", 0)),
            "by_processes": {P: r["max_robots"] for P, r in by_p.items()},
            "throughput_estimate": throughput(by_p, Ts, limit),
            "recorder_counts": fleet_recs.get(name),
            "details": by_p,
        }
        for name, by_p in fleet_out.items()
    }
    head_case = opt.fleet_cases[0] if opt.fleet_cases else None
    head = by_case.get(head_case, {"robots_per_process": 0, "by_processes": {}, "details": {}})
    return {
        "robots_per_process": head["robots_per_process"],
        "case": head_case,
        "timing": head.get("timing"),
        "recorder": head.get("recorder"),
        "Ts_s": Ts,
        "criterion_ms": round(limit, 3),
        "recorder_counts": head.get("recorder_counts"),
        "by_processes": head["by_processes"],
        "throughput_estimate": head.get("throughput_estimate", {}),
        "details": head["details"],
        "cases": {n: {k: v for k, v in d.items() if k != "details"} for n, d in by_case.items()},
        "details_by_case": {n: d["details"] for n, d in by_case.items()},
    }


# --------------------------------------------------------------------------- the floor
FLOOR_GAP_S = 0.1
"""The pause between two ticks of :func:`measure_recorder_floor` [s]."""
FLOOR_IDLE_S = 2.0
"""How long a subscriber's idle CPU is read before the ticks [s] (taken off its figure)."""


def measure_recorder_floor(run: _Run, topo: _Topology, ticks: list[list[tuple[str, bytes]]],
                           gap_s: float = FLOOR_GAP_S) -> dict:  # fmt: skip
    """The recorder's CPU per message against its floor, on the same fleet ticks through
    the same router: ``tubempc recorder`` and a bare subscriber (``python -m services.netbench
    sink``: every sample of ``tubempc/**`` delivered into Python, its key, bytes and time
    read, nothing else: Zenoh's part, which no recorder in Python avoids), alternated
    ``floor_rounds`` times, each a process of its own. A subscriber's CPU while idle (read for
    :data:`FLOOR_IDLE_S` first: heartbeats, flushes) is taken off; CPU times to the ns
    (:func:`_cpu_exact_s`: at 6000 messages a 10 ms tick of ``/proc/<pid>/stat`` would be 1.7 µs
    a message). Also this process's CPU per
    put (the publishing thread only). Returns per message [µs] each round's figure, what each
    subscriber received, and the ratio of the medians ``recorder / sink``."""
    names = sorted({k for tick in ticks for k, _ in tick})
    pubs = {k: bus.declare_publisher(topo.session, k) for k in names}
    n = sum(len(t) for t in ticks)
    per: dict[str, list[float]] = {"recorder": [], "sink": [], "put": []}
    received: dict[str, list[int | None]] = {"recorder": [], "sink": []}
    try:
        for i in range(run.opt.floor_rounds):
            for who in ("recorder", "sink"):
                path = run.work / f"rec-floor-{i}.mcap"
                if who == "recorder":
                    child = run.recorder(topo, f"recorder-floor-{i}", path)
                else:
                    argv = [sys.executable, "-m", "services.netbench", "sink", *topo.child_args()]
                    child = _Child(f"sink-floor-{i}", argv, run.logs)
                with _started([child]):
                    topo.wait_for([who if who == "recorder" else SINK_SERVICE],
                                  run.opt.start_timeout_s, [child])  # fmt: skip
                    time.sleep(0.3)  # its subscription reaches the router
                    pid = child.proc.pid
                    idle0, i0 = _cpu_exact_s(pid), time.monotonic()
                    time.sleep(FLOOR_IDLE_S)
                    c0, t0 = _cpu_exact_s(pid), time.monotonic()
                    put = 0.0
                    for tick in ticks:
                        p0 = time.thread_time()
                        for key, data in tick:
                            bus.put_bytes(pubs[key], data)
                        put += time.thread_time() - p0
                        time.sleep(gap_s)
                    time.sleep(0.5)  # the last tick taken in
                    c1, t1 = _cpu_exact_s(pid), time.monotonic()
                if None in (idle0, c0, c1):
                    continue
                idle_rate = (c0 - idle0) / (t0 - i0)
                busy = max(0.0, (c1 - c0) - idle_rate * (t1 - t0))
                per[who].append(round(busy / n * 1e6, 2))
                if who == "recorder":
                    per["put"].append(round(put / n * 1e6, 2))
                    received["recorder"].append(_floor_count(path, pubs))
                else:
                    received["sink"].append(_sink_count(child.tail()))
    finally:
        bus.close(*pubs.values())
    rec_us, sink_us = per["recorder"], per["sink"]
    return {
        "messages": n,
        "ticks": len(ticks),
        "per_message_us": per,
        "received": received,
        "recorder_over_sink": (round(float(np.median(rec_us)) / float(np.median(sink_us)), 2)
                               if rec_us and sink_us and np.median(sink_us) > 0 else None),
    }  # fmt: skip


def _floor_count(path: Path, pubs: dict) -> int | None:
    """The messages of the ticks' keys in the floor's recording."""
    try:
        return sum(1 for x in rec.read_messages(path) if x.topic in pubs)
    except Exception:  # noqa: BLE001 - a count for the record only
        return None


def _sink_count(log: str) -> int | None:
    """The count the sink printed on its way out (``received N``)."""
    for line in reversed(log.splitlines()):
        if line.startswith("received "):
            with contextlib.suppress(ValueError):
                return int(line.split()[1])
    return None


# --------------------------------------------------------------------------- child processes
def _child(argv: list[str] | None = None) -> int:
    """``python -m services.netbench echo --connect EP``: answer every ping with a pong;
    ``python -m services.netbench sink --connect EP``: take in every sample of ``tubempc/**``
    (its key, bytes and time read), doing nothing else, and print ``received N`` on the way
    out."""
    p = argparse.ArgumentParser(prog="python -m services.netbench")
    p.add_argument("role", choices=("echo", "sink"))
    p.add_argument("--mode", choices=("peer", "client"), default="client")
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--max-life", type=float, default=1800.0, help="exit after this many s")
    a = p.parse_args(argv)
    conf = bus.make_config(a.mode, a.connect, a.listen)
    if a.role == "sink":
        return _sink(conf, a.max_life)
    with bus.open_session(conf) as session:
        stop = bus.install_stop_handler()
        pong = bus.declare_publisher(session, PONG_KEY, qos="state")
        sub = bus.subscribe(session, PING_KEY, lambda r: bus.put_bytes(pong, r.payload))
        token = bus.declare_alive(session, ECHO_SERVICE)
        try:
            stop.wait(a.max_life)
        finally:
            bus.close(sub, token, pong)
    return 0


def _sink(conf, max_life_s: float) -> int:
    """The bare subscriber of :func:`measure_recorder_floor`."""
    count, last = [0], [None]

    def take(r) -> None:
        last[0] = (r.key, r.payload, r.time_ns)  # what any subscriber reads of a sample
        count[0] += 1

    with bus.open_session(conf) as session:
        stop = bus.install_stop_handler()
        sub = bus.subscribe(session, keys.ALL, take)
        token = bus.declare_alive(session, SINK_SERVICE)
        try:
            stop.wait(max_life_s)
        finally:
            bus.close(sub, token)
    print(f"received {count[0]}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_child())
