"""The controller service: states in, commands out, for every robot whose key it serves.

Fetches the design artefact from the design service (or loads a cached file when the service is
down), refuses one whose problem hash does not match its own scenario's, then answers each
``State`` with a ``Command`` and a ``Diagnostics`` computed by the core controller
(:func:`tubempc.controllers.make_controller`). One process serves many robots; several processes
share a fleet by serving different key expressions (``fleet_prefix``).

The Zenoh callback only enqueues; the loop takes, per robot, the newest state it has not
answered yet (older, duplicated or reordered states are skipped and counted). Payloads that
fail validation (states, design info) are counted in :class:`ControllerStats`, logged, and
reported in a ``rejected`` Event (at most one per :data:`REPORT_S`); nothing is answered for
them. The per-robot controllers of a known fleet (``robots``), and the batch solvers they will
use, are built before the service announces itself; a new process starts every robot with a
fresh nominal state.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tubempc import keys
from tubempc import messages as m
from tubempc.admission import StepFilter
from tubempc.artefact import DesignArtefact, from_bytes, load
from tubempc.controllers import make_controller
from tubempc.controllers.base import Observation
from tubempc.controllers.fleet import FleetStepper
from tubempc.errors import ArtefactError
from tubempc.progress import EXTRA_STEPS_FACTOR
from tubempc.robot.design import design_problem
from tubempc.scenario import Scenario, build_reference

from . import bus
from .common import EventLog, Heartbeat

__all__ = ["ControllerStats", "fetch_artefact", "main"]

SERVICE = "controller"
PLANT_ALIVE = f"{keys.PREFIX}/alive/plant$*"
"""The liveliness tokens of the plant(s) this controller watches (``peer_lost`` Events)."""
_log = logging.getLogger("tubempc.controller")
REPORT_S = 0.5
"""Shortest interval between two ``rejected`` Events / log lines [s]."""


@dataclass
class ControllerStats:
    """What one controller run did. ``invalid_states`` / ``invalid_design_info``: payloads
    refused by validation (each counted, logged, reported in a ``rejected`` Event);
    ``skipped_states``: valid states not answered (duplicated, reordered, or superseded by a
    newer one of the same robot); ``resets``: nominal states re-initialised after a gap, or
    fresh controllers built for a robot whose plant started a new run (its ``k`` and ``seq``
    back at 0); ``plant_lost``: plant liveliness tokens seen going away;
    ``robots_started``: per-robot controllers created (new, so a restarted process starts
    every robot afresh); ``errors``: steps that raised (logged, no command sent);
    ``batches`` / ``batched_steps``: fleet batches stepped and the robot steps in them;
    ``solver_setups``: PIQP set-ups of their stacks (done when the fleet is known or grows, and
    again after a failed solve: not per step)."""

    commands: int = 0
    invalid_states: int = 0
    invalid_design_info: int = 0
    skipped_states: int = 0
    resets: int = 0
    robots_started: int = 0
    errors: int = 0
    batches: int = 0
    batched_steps: int = 0
    solver_setups: int = 0
    rejected_events: int = 0
    bad_design_replies: int = 0
    plant_lost: int = 0
    design_hash: str = ""
    design_source: str = ""


def fetch_artefact(
    session,
    scenario: Scenario,
    *,
    cache: str | Path | None = None,
    timeout_s: float = 60.0,
    stop: threading.Event | None = None,
    log=None,
    stats: ControllerStats | None = None,
) -> DesignArtefact:
    """The design artefact for ``scenario``: from the design service, else from ``cache``.

    The design service is asked every second until ``timeout_s``; a reply whose problem hash is
    not this scenario's is refused (:class:`ArtefactError`). A cached file is used at once when
    the service does not answer within a few seconds, and is refreshed by the service's copy.
    A reply that is not a valid artefact (any process may answer on the key) is skipped,
    counted in ``stats.bad_design_replies`` and logged; the other replies are still read.
    """
    want = design_problem(scenario).problem_hash()
    cached = None
    if cache is not None and Path(cache).exists():
        cached = load(cache)  # ArtefactError on a corrupt file
        if cached.problem_hash != want:
            raise ArtefactError(
                f"cached artefact {cache} is for problem {cached.problem_hash[:12]}, "
                f"this scenario needs {want[:12]}"
            )
    deadline = time.monotonic() + (min(timeout_s, 3.0) if cached is not None else timeout_s)
    last_error = "no reply"
    while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
        mismatch = None
        for reply in session.get(keys.DESIGN, timeout=2.0):
            if reply.ok is None:
                last_error = str(reply.err.payload.to_string()) if reply.err else "error reply"
                continue
            try:
                art = from_bytes(bytes(reply.ok.payload))  # verifies the content hash
            except (ArtefactError, ValueError) as e:  # any process may answer: skip garbage
                last_error = f"refused a reply: {e}"[:300]
                if stats is not None:
                    stats.bad_design_replies += 1
                if log is not None:
                    log("rejected", f"design reply refused: {e}"[:1000])
                continue
            if art.problem_hash != want:
                mismatch = art.problem_hash
                continue
            if cache is not None:
                from tubempc.artefact import save

                try:
                    save(art, cache)
                except OSError:
                    pass
            if stats is not None:
                stats.design_source = "service"
            return art
        if mismatch is not None:
            raise ArtefactError(
                f"the design service serves problem {mismatch[:12]}, this "
                f"scenario needs {want[:12]}: start it with the same scenario"
            )
        time.sleep(0.5)
    if cached is not None:
        if log is not None:
            log("design_cached", f"design service silent ({last_error}); using {cache}")
        if stats is not None:
            stats.design_source = "cache"
        return cached
    raise ArtefactError(
        f"no design artefact: the design service did not answer within {timeout_s} s "
        "and no cached artefact was given (--artefact FILE)"
    )


@contextlib.contextmanager
def _switch_interval(seconds: float):
    previous = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    try:
        yield
    finally:
        sys.setswitchinterval(previous)


def main(
    conf,
    scenario: Scenario,
    *,
    controller: str = "online",
    fleet_prefix: str | None = None,
    robots: list[str] | None = None,
    artefact_cache: str | Path | None = None,
    design_timeout_s: float = 60.0,
    name: str | None = None,
    stop_event: threading.Event | None = None,
    ready_event: threading.Event | None = None,
    switch_interval_s: float = 0.0005,
    min_batch: int = 4,
    gather_s: float = 0.0003,
    gather_max_s: float = 0.003,
) -> ControllerStats:
    """Serve ``tubempc/<fleet_prefix>*/state`` (or exactly ``robots``) until stopped.

    States that arrive together are answered together: from ``min_batch`` robots on, the
    online tube MPCs are stepped as one batch (:class:`tubempc.controllers.fleet.FleetStepper`;
    same commands, less CPU per robot); ``min_batch=0`` steps every robot on its own. An
    online controller that batches and serves more than one robot waits, after a state, for
    ``gather_s`` without a new one (at most ``gather_max_s``) before it steps what it has: a
    tick's burst is then one batch. Otherwise a state is answered at once."""
    if not (0.0 <= gather_s < 1e3 and 0.0 <= gather_max_s < 1e3):
        raise ValueError(
            f"gather_s and gather_max_s must be in [0, 1000) s: {gather_s}, {gather_max_s}"
        )
    service = name or (SERVICE if fleet_prefix is None else f"{SERVICE}-{fleet_prefix}")
    stats = ControllerStats()
    ref = build_reference(scenario)
    # Hand the interpreter lock over faster between Zenoh's callback thread and this loop:
    # the default 5 ms switch interval shows in the loop latency's tail.
    with _switch_interval(switch_interval_s), bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        log = EventLog(session, service)
        artefact = None
        if controller != "lf":
            artefact = fetch_artefact(
                session,
                scenario,
                cache=artefact_cache,
                timeout_s=design_timeout_s,
                stop=stop,
                log=log,
                stats=stats,
            )
            stats.design_hash = artefact.content_hash
        inbox: queue.SimpleQueue = queue.SimpleQueue()

        def on_state(sample) -> None:  # a Zenoh callback: never raises
            try:
                inbox.put((str(sample.key_expr), bytes(sample.payload)))
            except Exception:  # noqa: BLE001 - counted; the loop goes on
                stats.errors += 1

        if robots:
            subs = [session.declare_subscriber(keys.state(r), on_state) for r in robots]
        else:
            subs = [session.declare_subscriber(keys.all_states(fleet_prefix), on_state)]
        subs.append(session.declare_subscriber(keys.DESIGN_INFO, on_state))
        # A known fleet gets its per-robot controllers before the plant can see this service
        # (building one takes ~25 ms: 100 of them at the first state would miss periods).
        ready_made = {r: make_controller(controller, scenario, artefact) for r in robots or ()}
        stepper = FleetStepper(min_batch=min_batch if min_batch > 0 else 1 << 30)

        def prepare(fleet) -> None:
            """Set up the batch solvers this fleet's bursts can use now, not while serving (a
            failure only costs the set-ups later: it is logged, never raised)."""
            try:
                stepper.prepare(fleet)
            except Exception as e:  # noqa: BLE001 - an optimisation must not stop the service
                stats.errors += 1
                log("error", f"preparing the batch solvers: {type(e).__name__}: {e}")

        prepare(list(ready_made.values()))
        lost_plants: queue.SimpleQueue = queue.SimpleQueue()

        def on_plant_alive(svc: str, alive: bool) -> None:  # a Zenoh thread: only enqueue
            if not alive:
                lost_plants.put(svc)

        plant_watch = bus.watch_alive(session, PLANT_ALIVE, on_plant_alive, history=False)
        token = bus.declare_alive(session, service)
        log(
            "started",
            json.dumps(
                {
                    "controller": controller,
                    "design_hash": stats.design_hash,
                    "design_source": stats.design_source,
                    "horizon": 0 if controller == "lf" else scenario.horizon,
                }
            ),
        )
        heart = Heartbeat(session, service)
        if ready_event is not None:
            ready_event.set()
        ctrls: dict = {}
        pubs: dict = {}
        # The run's step rule (tubempc.admission): a state beyond the run's last step or far
        # ahead of the step in progress is refused as invalid, never answered.
        gate = StepFilter(max_k=EXTRA_STEPS_FACTOR * len(ref))  # (a run re-timed after outages)
        last_seen: dict[str, tuple[int, int]] = {}  # robot -> (seq, stamp_ns) of its last state
        seqs: dict[str, int] = {}
        reported = [0, 0]  # invalid states, invalid design info already reported
        last_error = [""]
        foreign_designs: set[str] = set()

        def refuse(key: str, err: Exception) -> None:
            last_error[0] = f"{key[:100]}: {err}"[:500]

        last_report = [0.0]

        def report_rejections(force: bool = False) -> None:
            """At most one ``rejected`` Event and log line per ``REPORT_S`` (a flood of bad
            input must not become a flood of events)."""
            now = [stats.invalid_states, stats.invalid_design_info]
            if now == reported or (not force and time.monotonic() - last_report[0] < REPORT_S):
                return
            last_report[0] = time.monotonic()
            n = sum(now) - sum(reported)
            reported[:] = now
            stats.rejected_events += 1
            log(
                "rejected",
                json.dumps(
                    {
                        "invalid_states": now[0],
                        "invalid_design_info": now[1],
                        "last": last_error[0],
                    }
                ),
            )
            _log.warning("%s: %d message(s) refused (%s)", service, n, last_error[0])

        def on_design_info(payload: bytes) -> None:
            try:
                info = m.decode(payload, m.DesignInfo)
            except m.MessageError as e:
                stats.invalid_design_info += 1
                refuse(keys.DESIGN_INFO, e)
                return
            if artefact is not None and info.design_hash != stats.design_hash:
                if info.design_hash not in foreign_designs:  # report each foreign design once
                    foreign_designs.add(info.design_hash)
                    log(
                        "design_mismatch",
                        f"design {info.design_hash[:12]} announced; serving "
                        f"{stats.design_hash[:12]} (unchanged)",
                    )

        def report_lost_plants() -> None:
            while True:
                try:
                    svc = lost_plants.get_nowait()
                except queue.Empty:
                    return
                stats.plant_lost += 1
                _log.warning("%s: plant %s went away", service, svc)
                log("peer_lost", json.dumps({"peer": svc}))

        def new_run(robot: str, st: m.State) -> bool:
            """Is ``st`` the state of a new plant run for a robot already served? A new run
            starts again at k = 0 and seq = 0 (a reordered or delayed state of the same run has
            a lower seq but is not a new run: it is skipped as stale)."""
            prev = last_seen.get(robot)
            last_seen[robot] = (st.seq, st.stamp_ns)
            if robot not in ctrls or prev is None:
                return False
            return st.k == 0 and st.seq == 0 and (st.seq, st.stamp_ns) != prev

        batching = controller == "online" and min_batch > 0  # only then is a burst gathered

        def publish_command(robot: str, st: m.State, cmd, V: np.ndarray) -> tuple[int, int]:
            seq = seqs[robot]
            seqs[robot] += 1
            now = time.time_ns()
            bus.put_message(
                pubs[robot][0],
                m.Command(
                    robot=robot,
                    seq=seq,
                    stamp_ns=now,
                    k=st.k,
                    V=np.clip(V, -m.MAX_SET_POINT, m.MAX_SET_POINT),
                    u=cmd.u,
                    e=cmd.e,
                    status=cmd.status,
                    step_time_ms=cmd.step_time_s * 1e3,
                    design_hash=stats.design_hash,
                    run=st.run,
                ),
            )
            stats.commands += 1
            return seq, now

        def publish_diagnostics(robot: str, st: m.State, cmd, seq: int, now: int) -> None:
            d = cmd.diag
            bus.put_message(
                pubs[robot][1],
                m.Diagnostics(
                    robot=robot,
                    seq=seq,
                    stamp_ns=now,
                    k=st.k,
                    qp_status=str(d.get("qp_status", "none") or "none"),
                    qp_iterations=int(d.get("qp_iterations", 0)),
                    qp_time_ms=float(d.get("qp_time_ms", 0.0)),
                    tube_time_ms=float(d.get("tube_time_ms", 0.0)),
                    fallback="none" if cmd.status == "ok" else cmd.status,
                    tube_support=np.asarray(d.get("tube_support", []), float),
                    tightened_x_b=np.asarray(d.get("tightened_x_b", []), float),
                    tightened_u_b=np.asarray(d.get("tightened_u_b", []), float),
                    nominal_state=np.asarray(d.get("nominal_state", np.zeros(3)), float),
                    nominal_plan=np.asarray(d.get("nominal_plan", []), float).ravel(),
                ),
            )

        last_error_report = [0.0]

        def log_error(text: str) -> None:
            """An ``error`` Event and a log line, at most one per ``REPORT_S`` (every error
            is counted in ``stats.errors``)."""
            if time.monotonic() - last_error_report[0] < REPORT_S:
                return
            last_error_report[0] = time.monotonic()
            _log.warning("%s: %s", service, text[:500])
            log("error", text[:1000])

        def take_state(key: str, payload: bytes, newest: dict) -> None:
            """Decode one state and keep it in ``newest`` if it is to be answered."""
            if key == keys.DESIGN_INFO:
                on_design_info(payload)
                return
            try:
                robot = keys.robot_of(key)
                st = m.decode(payload, m.State)
                if st.robot != robot:
                    raise m.MessageError("robot id does not match the key", "robot")
                verdict = gate.classify(robot, st.k)  # the run's bounds on k
                if st.ref_index > len(ref):
                    raise m.MessageError(f"reference sample {st.ref_k} beyond the run's", "ref_k")
            except Exception as e:  # noqa: BLE001 - any bad payload: refused, counted
                stats.invalid_states += 1
                refuse(key, e)
                return
            if new_run(robot, st):
                # A new plant run restarts at k = 0: nothing of the old one is kept.
                gate.forget(robot)
                newest.pop(robot, None)
                ctrls[robot] = make_controller(controller, scenario, artefact)
                stats.resets += 1
                log("new_run", json.dumps({"robot": robot, "k": st.k, "seq": st.seq}))
                verdict = "new"
            if st.status == "done":
                return
            if verdict == "old":
                stats.skipped_states += 1  # duplicate or reordered
                return
            if robot in newest:
                stats.skipped_states += 1
            if robot not in newest or st.k > newest[robot].k:
                newest[robot] = st

        try:
            while not stop.is_set():
                heart.beat()  # from the loop itself: a stuck loop stops beating
                try:
                    report_rejections()
                    report_lost_plants()
                    try:
                        first = inbox.get(timeout=0.1)
                    except queue.Empty:
                        continue
                    batch = [first]
                    # Drain (answer only the newest state of each robot). Serving a fleet, a
                    # burst of states (one tick of every robot) trickles in over a millisecond
                    # or so: wait for a quiet gap of `gather_s` (at most `gather_max_s` in all)
                    # so that the burst is stepped as one batch rather than a slice and the rest.
                    wait = gather_s if batching and len(ctrls) + len(ready_made) > 1 else 0.0
                    t_first = time.monotonic()
                    while len(batch) < 100_000:
                        try:
                            batch.append(inbox.get(timeout=wait) if wait else inbox.get_nowait())
                        except queue.Empty:
                            break
                        if wait and time.monotonic() - t_first > gather_max_s:
                            wait = 0.0
                    newest: dict[str, m.State] = {}
                    for key, payload in batch:
                        try:
                            take_state(key, payload, newest)
                        except Exception as e:  # noqa: BLE001 - one state's failure, not the loop's
                            stats.errors += 1
                            log_error(f"state on {key[:100]}: {type(e).__name__}: {e}")
                    todo = []  # (robot, state, controller, observation)
                    started = stats.robots_started
                    for robot, st in newest.items():
                        try:
                            if robot not in ctrls:  # a new nominal state: nothing carried over
                                ctrls[robot] = ready_made.pop(robot, None) or make_controller(
                                    controller, scenario, artefact
                                )
                                pubs[robot] = (
                                    bus.command_publisher(session, robot),
                                    bus.diagnostics_publisher(session, robot),
                                )
                                seqs[robot] = 0
                                stats.robots_started += 1
                                log("serving", json.dumps({"robot": robot, "k": st.k}))
                            ctrl = ctrls[robot]
                            previous = gate.answered(robot, st.k)
                            if previous is not None and st.k != previous + 1:
                                ctrl.reset()  # a gap: the nominal state no longer follows
                                stats.resets += 1
                            obs = Observation(
                                k=st.k,
                                t=st.t,
                                pose=st.pose,
                                slip_measured=st.slip_measured,
                                ref=ref.window(st.ref_index, ctrl.horizon),
                            )
                            todo.append((robot, st, ctrl, obs))
                        except Exception as e:  # noqa: BLE001 - one robot's failure, not the loop's
                            stats.errors += 1
                            log_error(f"{robot} step {st.k}: {type(e).__name__}: {e}")
                    if stats.robots_started != started and batching:
                        # New robots (a fleet found by prefix): the stacks the grown fleet's bursts
                        # can use are set up now, at its start, not one by one while it runs.
                        prepare(list(ctrls.values()))
                    if not todo:
                        continue
                    try:
                        answers = stepper.step([t[2] for t in todo], [t[3] for t in todo])
                    except Exception as e:  # noqa: BLE001 - never crash the loop
                        answers = [e] * len(todo)
                    stats.batches, stats.batched_steps = stepper.batches, stepper.batched
                    stats.solver_setups = stepper.setups
                    sent = []  # every command first (the robots wait for them), then diagnostics
                    for (robot, st, _, _), cmd in zip(todo, answers):
                        try:
                            if isinstance(cmd, Exception):
                                raise cmd
                            V = np.asarray(cmd.V, float)
                            if not np.all(np.isfinite(V)):
                                raise FloatingPointError("non-finite command")
                        except Exception as e:  # noqa: BLE001 - never crash the loop
                            stats.errors += 1
                            log("error", f"{robot} step {st.k}: {type(e).__name__}: {e}")
                            continue
                        try:
                            sent.append((robot, st, cmd, *publish_command(robot, st, cmd, V)))
                        except Exception as e:  # noqa: BLE001 - one robot's, never the loop's
                            stats.errors += 1
                            log("error", f"{robot} command {st.k}: {type(e).__name__}: {e}")
                    for robot, st, cmd, seq, now in sent:
                        try:
                            publish_diagnostics(robot, st, cmd, seq, now)
                        except Exception as e:  # noqa: BLE001 - one robot's, never the loop's
                            stats.errors += 1
                            log("error", f"{robot} diagnostics {st.k}: {type(e).__name__}: {e}")
                except Exception as e:  # noqa: BLE001 - no step may end the loop
                    stats.errors += 1
                    log_error(f"loop: {type(e).__name__}: {e}")
        finally:
            plant_watch.undeclare()
            for sub in subs:
                sub.undeclare()
            report_lost_plants()
            report_rejections(force=True)
            log("stopped", json.dumps(stats.__dict__))
            token.undeclare()
            time.sleep(0.05)
    return stats
