"""The controller service: states in, commands out, for every robot whose key it serves.

Fetches the design artefact from the design service (or loads a cached file when the service is
down), refuses one whose problem hash does not match its own scenario's, then answers each
``State`` with a ``Command`` and a ``Diagnostics`` computed by the core controller
(:func:`tubempc.controllers.make_controller`). One process serves many robots; several processes
share a fleet by serving different key expressions (``fleet_prefix``).

The states come through a subscription per robot (a Zenoh callback each, what an access
control binding a controller to its robot ids allows) or, serving a prefix, through one
subscription whose states wait in Zenoh's own queue (:func:`services.bus.subscribe_queued`:
the solver holding the interpreter lock no longer stalls the transport; measured faster for
a fleet's burst, ``docs/performance-network.md``). Either only hands the sample to the
one bounded intake (:class:`tubempc.loop.intake.Intake`: at most :data:`INBOX_MAX` samples,
:data:`INBOX_KEY_MAX_BYTES` of one key; a flood on one robot's key, even from a peer with the
run's credentials, is dropped and counted in ``dropped_samples`` while every other robot is
answered); the loop takes, per robot, the newest state it has not answered yet (older,
duplicated or reordered states are skipped and counted). Payloads that fail validation
(states, design info) are counted in :class:`ControllerStats`, logged, and reported in a
``rejected`` Event (at most one per :data:`REPORT_S`); nothing is answered for them. The
per-robot controllers of a known fleet (``robots``), and the batch solvers they will use, are
built before the service announces itself; a new process starts every robot with a fresh
nominal state.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from tubempc import kinds
from tubempc.artefact import DesignArtefact, from_bytes, load, save
from tubempc.controllers.fleet import FleetStepper
from tubempc.errors import ArtefactError
from tubempc.loop import ControllerSession, ControllerStats, RejectionReport
from tubempc.loop.intake import Intake
from tubempc.loop.spec import RunSpec
from tubempc.scenario import Scenario
from tubempc.wire import keys
from tubempc.wire import messages as m

from . import bus
from .common import EventLog, Heartbeat, declare_ready

__all__ = ["ControllerStats", "ControllerOptions", "fetch_artefact", "await_run", "main"]

SERVICE = "controller"
PLANT_ALIVE = f"{keys.PREFIX}/alive/plant$*"
"""The liveliness tokens of the plant(s) this controller watches (``peer_lost`` Events)."""
_log = logging.getLogger("tubempc.controller")
REPORT_S = 0.5
"""Shortest interval between two ``rejected`` Events / log lines [s]."""


def fetch_artefact(
    session,
    spec: RunSpec | Scenario,
    *,
    cache: str | Path | None = None,
    timeout_s: float = 60.0,
    stop: threading.Event | None = None,
    log=None,
    stats: ControllerStats | None = None,
) -> DesignArtefact:
    """The design artefact of the run (``spec``, or a robot scenario): from the design
    service, else from ``cache``.

    The design service is asked every second until ``timeout_s``; a reply whose problem hash is
    not this run's is refused (:class:`ArtefactError`). A cached file is used at once when
    the service does not answer within a few seconds, and is refreshed by the service's copy.
    A reply that is not a valid artefact (any process may answer on the key) is skipped,
    counted in ``stats.bad_design_replies`` and logged; the other replies are still read.
    """
    spec = kinds.as_spec(spec)
    want = spec.design_problem().problem_hash()
    kind = spec.noun
    cached = None
    if cache is not None and Path(cache).exists():
        cached = load(cache)  # ArtefactError on a corrupt file
        if cached.problem_hash != want:
            raise ArtefactError(
                f"cached artefact {cache} is for problem {cached.problem_hash[:12]}, "
                f"this {kind} needs {want[:12]}"
            )
    deadline = time.monotonic() + (min(timeout_s, 3.0) if cached is not None else timeout_s)
    last_error = "no reply"
    while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
        mismatch = None
        for reply in bus.ask(session, keys.DESIGN, timeout_s=2.0):
            if reply.payload is None:
                last_error = reply.error
                continue
            try:
                art = from_bytes(reply.payload)  # verifies the content hash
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
                try:
                    save(art, cache)
                except OSError:
                    pass
            if stats is not None:
                stats.design_source = "service"
            return art
        if mismatch is not None:
            raise ArtefactError(
                f"the design service serves problem {mismatch[:12]}, this {kind} needs "
                f"{want[:12]}: start it with the same {kind}"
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


def await_run(session, *, timeout_s: float = 60.0, stop: threading.Event | None = None,
              poll_s: float = 0.5) -> tuple[RunSpec, bytes]:  # fmt: skip
    """The run the plant announces: its ``RunInfo``, heard on ``tubempc/run/info`` or asked
    for there (the plant answers the query for the rest of its run, so a controller that
    starts late or again gets it too), as a :class:`~tubempc.loop.spec.RunSpec` and the
    announcement's payload (its nonce binds the states served). Raises
    :class:`TimeoutError` if none comes within ``timeout_s``; an announcement that does not
    decode or describe a run is skipped (any process may answer)."""
    # (bounded: any process may flood the key while this waits; what does not fit is dropped)
    heard = Intake(ANNOUNCEMENTS_MAX, key_max_bytes=INBOX_KEY_MAX_BYTES)
    sub = bus.subscribe(session, keys.RUN_INFO, heard)
    deadline = time.monotonic() + timeout_s
    last = "no announcement"
    try:
        while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
            payloads = []
            for reply in bus.ask(session, keys.RUN_INFO, timeout_s=min(poll_s * 2, 2.0)):
                if reply.payload is not None:
                    payloads.append(reply.payload)
            payloads += [item[1] for item in heard.take()]
            for payload in payloads:
                try:
                    return kinds.from_run_info(m.decode(payload, m.RunInfo)), payload
                except (m.MessageError, ValueError, TypeError) as e:
                    last = f"refused an announcement: {e}"[:300]
            time.sleep(poll_s)
    finally:
        bus.close(sub)
    raise TimeoutError(f"no run announced on {keys.RUN_INFO} within {timeout_s} s ({last})")


def _drain(
    inbox,
    first,
    wait_s: float,
    gather_max_s: float,
    *,
    expect: int = 0,
    burst_max_s: float = 0.0,
) -> list:
    """``first`` and what follows it in ``inbox`` (the newest state of each robot is answered).
    Serving a fleet, a burst of states (one tick of every robot) trickles in over a millisecond
    or so: with ``wait_s`` > 0, wait for a quiet gap of ``wait_s`` (at most ``gather_max_s`` in
    all) so that the burst is stepped as one batch rather than a slice and the rest.

    A synchronous tick of a large fleet takes longer to come in (the plant publishes its
    states one after the other: ~12 ms for 500), and stepping a first slice meanwhile starves
    the rest (their callbacks wait for the interpreter lock the step holds). So once
    ``BURST_MIN`` states have come together, of more ``expect`` robots served, it is a burst:
    the quiet gap no longer ends the wait; ``expect`` states do (the size of the last
    bursts: a tick brings the same robots; at first every robot served), a quiet gap of
    ``BURST_GAP_S``, or ``burst_max_s`` in all. (Robots sampling at their own instants
    rarely come 16 within 0.3 ms of each other; when they do, the wait is still bounded.)"""
    batch = [first]
    t_first = time.monotonic()
    burst_at = BURST_MIN if expect > BURST_MIN else 0
    while len(batch) < 100_000:
        if burst_at and len(batch) >= burst_at:
            return _drain_burst(inbox, batch, expect, t_first + burst_max_s)
        try:
            batch.append(inbox.get(timeout=wait_s) if wait_s else inbox.get_nowait())
        except queue.Empty:
            break
        if wait_s and time.monotonic() - t_first > gather_max_s:
            wait_s = 0.0
    return batch


def _drain_burst(inbox, batch: list, expect: int, deadline: float) -> list:
    """The rest of a fleet's burst (:func:`_drain`), taken in slices: a short sleep, then
    everything queued, until ``expect`` states, a quiet ``BURST_GAP_S`` or ``deadline`` (so
    the loop is not woken once per state while the burst comes in)."""
    quiet_since = time.monotonic()
    while len(batch) < expect and len(batch) < 100_000:
        n = len(batch)
        try:
            while True:
                batch.append(inbox.get_nowait())
        except queue.Empty:
            pass
        now = time.monotonic()
        if len(batch) > n:
            quiet_since = now
        elif now - quiet_since >= BURST_GAP_S or now >= deadline:
            break
        if len(batch) < expect:
            time.sleep(BURST_SLICE_S)
    return batch


INBOX_MAX = 65_536
"""Samples waiting for the controller's loop, at most (a tick of a 4096-robot fleet is 4096)."""
INBOX_KEY_MAX_BYTES = 2 * m.MAX_PAYLOAD_BYTES
"""Bytes of one key waiting, at most: a few thousand states of one robot (only its newest is
answered), or the largest announcement twice."""
ANNOUNCEMENTS_MAX = 64
"""Announcements heard while a controller waits for its run, kept at most until it reads them
(every ``poll_s``): a flood on the key is dropped beyond them."""
LOST_PLANTS_MAX = 256
"""Plants' tokens gone, kept until the loop reports them (every 0.1 s at most): any peer with
the run's credentials may declare and drop tokens on made-up names, never queued without end."""
ASK_RUN_S = 0.5
"""Shortest interval between two questions for the run's announcement (:meth:`_Serving.ask_run`)."""
BURST_MIN = 16
"""Fewest states of one gather that make it a fleet's burst (:func:`_drain`)."""
BURST_GAP_S = 0.002
"""The quiet gap that ends a fleet's burst [s] (:func:`_drain`)."""
BURST_SLICE_S = 0.0005
"""How long a fleet's burst is left to come in between two takes [s] (:func:`_drain_burst`)."""


@contextlib.contextmanager
def _switch_interval(seconds: float):
    previous = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    try:
        yield
    finally:
        sys.setswitchinterval(previous)


class _Serving:
    """One controller process serving its robots on an open session: the session of the
    core's rules (:class:`~tubempc.loop.ControllerSession`), the fleet's stepper, the
    publishers, the reports. :func:`main` is the recipe that drives it; every method counts
    and logs a failure, none raises into the loop."""

    def __init__(self, session, service: str, spec: RunSpec, controller: str, artefact,
                 stats: ControllerStats, log: EventLog, *, ready_made: dict, min_batch: int,
                 diag_every: int, burst_part: int):  # fmt: skip
        self.session, self.service, self.spec, self.stats, self.log = (
            session, service, spec, stats, log
        )
        self.artefact = artefact
        self.diag_every, self.burst_part = diag_every, burst_part
        self.stepper = FleetStepper(min_batch=min_batch if min_batch > 0 else 1 << 30)
        # The per-robot rules (which state to answer, new runs, gaps, the observation, the
        # wire messages) are the core's: tubempc.loop.ControllerSession.
        self.sess = ControllerSession(spec, lambda: spec.make_controller(controller, artefact),
                                      stats, ready_made=ready_made)  # fmt: skip
        self.batching = controller == "online" and min_batch > 0  # only then: a burst gathered
        self.pubs: dict = {}
        self.lost_plants = Intake(LOST_PLANTS_MAX, queue_max_bytes=0, key_max_bytes=0)
        self.foreign_designs: set[str] = set()
        self.rejections = RejectionReport(REPORT_S)
        self.last_error_report = 0.0
        self.recent_bursts: collections.deque = collections.deque(maxlen=3)
        self.asked_at = 0.0  # when the plant was last asked for its run (ask_run)

    # ------------------------------------------------------------------ reports
    def prepare(self, fleet) -> None:
        """Set up the batch solvers this fleet's bursts can use now, not while serving (a
        failure only costs the set-ups later: it is logged, never raised)."""
        try:
            self.stepper.prepare(fleet)
        except Exception as e:  # noqa: BLE001 - an optimisation must not stop the service
            self.stats.errors += 1
            self.log("error", f"preparing the batch solvers: {type(e).__name__}: {e}")

    def on_plant_alive(self, svc: str, alive: bool) -> None:  # a Zenoh thread: only enqueue
        if not alive:
            self.lost_plants.note(svc)

    def report_lost_plants(self) -> None:
        for svc, *_ in self.lost_plants.take():
            self.stats.plant_lost += 1
            _log.warning("%s: plant %s went away", self.service, svc)
            self.log("peer_lost", json.dumps({"peer": svc}))

    def report_rejections(self, force: bool = False) -> None:
        """A ``rejected`` Event and log line when refusals were counted (at most one per
        ``REPORT_S``)."""
        stats = self.stats
        counts = (stats.invalid_states, stats.invalid_design_info, stats.foreign_states,
                  stats.refused_announcements)  # fmt: skip
        if not self.rejections.update(counts, force):
            return
        stats.rejected_events += 1
        last = self.sess.last_error
        self.log("rejected", json.dumps({"invalid_states": counts[0],
                                         "invalid_design_info": counts[1],
                                         "foreign_states": counts[2],
                                         "refused_announcements": counts[3],
                                         "last": last}))  # fmt: skip
        _log.warning("%s: %d message(s) refused (%s)", self.service, self.rejections.new, last)

    def log_error(self, text: str) -> None:
        """An ``error`` Event and a log line, at most one per ``REPORT_S`` (every error is
        counted in ``stats.errors``)."""
        if time.monotonic() - self.last_error_report < REPORT_S:
            return
        self.last_error_report = time.monotonic()
        _log.warning("%s: %s", self.service, text[:500])
        self.log("error", text[:1000])

    def on_design_info(self, payload: bytes) -> None:
        stats = self.stats
        try:
            info = m.decode(payload, m.DesignInfo)
        except m.MessageError as e:
            stats.invalid_design_info += 1
            self.sess.last_error = f"{keys.DESIGN_INFO}: {e}"[:500]
            return
        if self.artefact is not None and info.design_hash != stats.design_hash:
            if info.design_hash not in self.foreign_designs:  # each foreign design once
                self.foreign_designs.add(info.design_hash)
                self.log("design_mismatch", f"design {info.design_hash[:12]} announced; "
                                            f"serving {stats.design_hash[:12]} (unchanged)")

    def _publishers(self, robot: str) -> None:
        if robot not in self.pubs:
            self.pubs[robot] = (
                bus.command_publisher(self.session, robot),
                bus.diagnostics_publisher(self.session, robot),
            )

    def _stepper_counts(self) -> None:
        st = self.stepper
        self.stats.batches, self.stats.batched_steps = st.batches, st.batched
        self.stats.solver_setups = st.setups

    # ------------------------------------------------------------------ serving
    def serve(self, batch: list) -> None:
        """Answer a batch of ``(key, payload, ...)`` (the intake's items, or replies) — one
        path for any kind and any number of agents (``ControllerSession.take``, ``plan``,
        ``Batch.step``, ``answer``): in parts of ``burst_part`` agents, each part's commands
        put as soon as it is stepped (they travel while the next part is stepped); the
        diagnostics after every command."""
        if len(batch) >= BURST_MIN:
            self.recent_bursts.append(len(batch))
        stats, sess = self.stats, self.sess
        newest: dict[str, m.Message] = {}
        for item in batch:
            key, payload = item[0], item[1]
            try:
                if key == keys.DESIGN_INFO:
                    self.on_design_info(payload)
                elif key == keys.RUN_INFO:
                    sess.announce(payload, newest)  # (its run's held states join the batch)
                else:
                    sess.take(key, payload, newest)
            except Exception as e:  # noqa: BLE001 - one state's failure, not the loop's
                stats.errors += 1
                self.log_error(f"state on {key[:100]}: {type(e).__name__}: {e}")
        items = list(newest.items())
        failed: set = set()
        later = []
        for lo in range(0, len(items), self.burst_part):
            later += self.serve_part(dict(items[lo : lo + self.burst_part]), failed)
        for agent, diag in later:
            if agent in failed:
                continue
            try:
                bus.put_message(self.pubs[agent][1], diag)
            except Exception as e:  # noqa: BLE001 - the command is out; only this is lost
                stats.errors += 1
                self.log_error(f"{agent} diagnostics: {type(e).__name__}: {e}")

    def serve_part(self, newest: dict, failed: set) -> list:
        """Plan, step and answer part of a batch, putting its commands; returns its
        diagnostics ``(agent, message)``, to be put after every command."""
        stats, sess = self.stats, self.sess
        started = stats.robots_started
        batch = sess.plan(newest)
        for agent in batch.first:
            self._publishers(agent)
        for agent, st, e in batch.errors:
            stats.errors += 1
            self.log_error(f"{agent} step {st.k}: {type(e).__name__}: {e}")
        for kind, text in sess.drain_events():
            self.log(kind, text)
        if stats.robots_started != started and self.batching:
            # New agents (a fleet found by prefix): the stacks the grown fleet's bursts can
            # use are set up now, at its start, not one by one while it runs.
            self.prepare(list(sess.controllers.values()))
        if not batch.agents:
            return []
        try:
            answers = batch.step(self.stepper)
        except Exception as e:  # noqa: BLE001 - never crash the loop: no command this time
            stats.errors += 1
            self.log_error(f"stepping {len(batch)} agent(s): {type(e).__name__}: {e}")
            return []
        self._stepper_counts()
        cmds, diags, errors = sess.answer(batch, answers, time.time_ns(),
                                          diag_every=self.diag_every)  # fmt: skip
        for agent, command in cmds:
            try:
                bus.put_message(self.pubs[agent][0], command)
            except Exception as e:  # noqa: BLE001 - no command for this agent
                stats.errors += 1
                failed.add(agent)
                self.log_error(f"{agent} command: {type(e).__name__}: {e}")
                continue
            stats.commands += 1
        for agent, k, e in errors:
            stats.errors += 1
            self.log_error(f"{agent} step {k}: {type(e).__name__}: {e}")
        return diags


    def ask_run(self) -> None:
        """States wait for a run's announcement that has not come (a ``RunInfo`` dropped on
        the way): ask the plant's queryable (at most once per :data:`ASK_RUN_S`, briefly)."""
        self.asked_at = time.monotonic()
        replies = [(keys.RUN_INFO, r.payload)
                   for r in bus.ask(self.session, keys.RUN_INFO, timeout_s=0.2)
                   if r.payload is not None]  # fmt: skip
        if replies:
            self.serve(replies)  # (as if heard: the held states of its run answered)

    def started(self, controller: str) -> None:
        """The ``started`` Event: what this process serves with (``replay --check`` reads it)."""
        self.log("started", self.sess.started_text(controller))

    def run(self, intake: Intake, stop, heart: Heartbeat,
            opt: ControllerOptions) -> None:  # fmt: skip
        """The loop: beat, report, take what came (gathered as :func:`_drain` says) and serve
        it, until ``stop``; no failure of a step ends it."""
        inbox = intake.queue
        while not stop.is_set():
            heart.beat()  # from the loop itself: a stuck loop stops beating
            try:
                self.report_rejections()
                self.report_lost_plants()
                try:
                    first = inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                served = len(self.sess.controllers) + len(self.sess.ready_made)
                wait = opt.gather_s if self.batching and served > 1 else 0.0
                # a tick brings the robots of the last ticks' bursts (at first: all served)
                expect = max(self.recent_bursts, default=served)
                batch = _drain(inbox, first, wait, opt.gather_max_s,
                               expect=expect if wait else 0,
                               burst_max_s=opt.burst_max_s)  # fmt: skip
                for item in batch:
                    intake.done(item)  # (taken: its bytes count no more)
                self.stats.dropped_samples = intake.dropped
                self.serve(batch)
                if time.monotonic() - self.asked_at >= ASK_RUN_S and self.sess.waiting():
                    self.ask_run()
            except Exception as e:  # noqa: BLE001 - no step may end the loop
                self.stats.errors += 1
                self.log_error(f"loop: {type(e).__name__}: {e}")


@dataclass(frozen=True)
class ControllerOptions:
    """How one controller process serves (the keyword arguments of :func:`main`; checked
    here, so a bad value is refused before a session opens).

    ``controller``: the run's controller (default: the kind's first). ``fleet_prefix``: serve
    ``tubempc/<prefix>*/state``; ``robots``: exactly these robots (with a prefix: the ones
    known in advance, built before the service announces itself). ``artefact_cache``: a
    design file used when the design service is silent. ``name``: the service's name
    (liveliness, events, its access-control identity). The rest tunes the intake:
    ``switch_interval_s`` (the interpreter's thread switch while serving), ``min_batch``
    (fewest robots stepped as one batch; 0: never), ``gather_s`` / ``gather_max_s`` (the quiet
    gap that ends a gather, and its longest wait), ``burst_max_s`` (the longest wait for a
    fleet's burst), ``burst_part`` (robots per stepped part), ``diag_every`` (diagnostics of
    every n-th command)."""

    controller: str | None = None
    fleet_prefix: str | None = None
    robots: list[str] | None = None
    artefact_cache: str | Path | None = None
    design_timeout_s: float = 60.0
    name: str | None = None
    switch_interval_s: float = 0.0005
    min_batch: int = 4
    gather_s: float = 0.0003
    gather_max_s: float = 0.003
    diag_every: int = 1
    burst_max_s: float = 0.025
    burst_part: int = 128

    def __post_init__(self) -> None:
        if self.robots and self.fleet_prefix is not None:
            outside = [r for r in self.robots if not r.startswith(self.fleet_prefix)]
            if outside:
                raise ValueError(f"robots {outside[:5]} do not start with the fleet prefix "
                                 f"{self.fleet_prefix!r}")  # fmt: skip
        if not (isinstance(self.diag_every, int) and 1 <= self.diag_every <= 10_000):
            raise ValueError(f"diag_every must be an integer in [1, 10000]: {self.diag_every!r}")
        if not 0.0 <= self.burst_max_s < 1e3:
            raise ValueError(f"burst_max_s must be in [0, 1000) s: {self.burst_max_s}")
        if not (isinstance(self.burst_part, int) and self.burst_part >= 1):
            raise ValueError(f"burst_part must be a positive integer: {self.burst_part!r}")
        if not (0.0 <= self.gather_s < 1e3 and 0.0 <= self.gather_max_s < 1e3):
            raise ValueError(f"gather_s and gather_max_s must be in [0, 1000) s: "
                             f"{self.gather_s}, {self.gather_max_s}")  # fmt: skip

    @property
    def service(self) -> str:
        """The service's name: ``name``, else ``controller`` (``controller-<prefix>``)."""
        if self.name:
            return self.name
        return SERVICE if self.fleet_prefix is None else f"{SERVICE}-{self.fleet_prefix}"


def _the_run(session, spec: RunSpec | None, opt: ControllerOptions, log: EventLog,
             stop) -> tuple[RunSpec, str, bytes | None]:  # fmt: skip
    """The run served (``spec``, or the plant's announcement when ``None``), its controller
    (checked against the kind's) and the announcement heard (or ``None``)."""
    announced = None
    if spec is None:  # asked of the plant, which starts stepping once it sees this service
        spec, announced = await_run(session, timeout_s=opt.design_timeout_s, stop=stop)
        log("run", json.dumps({"kind": spec.kind, "name": spec.name, "steps": spec.steps}))
    controller = opt.controller or spec.controllers[0]
    spec.check_controller(controller)
    return spec, controller, announced


def _subscribe(session, opt: ControllerOptions) -> tuple[Intake, list]:
    """The intake and the subscriptions whose samples go to it: the states (one per robot,
    what an access control per robot allows, or one queued by Zenoh for a prefix), the
    design's and the run's announcements (the run nonce the states are bound to)."""
    on_state = Intake(INBOX_MAX, key_max_bytes=INBOX_KEY_MAX_BYTES)  # (never raises)
    if opt.robots and opt.fleet_prefix is None:
        subs = [bus.subscribe(session, keys.state(r), on_state) for r in opt.robots]
    else:  # one subscription: its states wait in Zenoh's queue, not on the lock
        subs = [bus.subscribe_queued(session, keys.all_states(opt.fleet_prefix), on_state)]
    return on_state, [*subs, bus.subscribe(session, keys.DESIGN_INFO, on_state),
                   bus.subscribe(session, keys.RUN_INFO, on_state)]  # fmt: skip


def main(
    conf,
    spec: RunSpec | Scenario | None,
    options: ControllerOptions | None = None,
    *,
    stop_event: threading.Event | None = None,
    ready_event: threading.Event | None = None,
    **kw,
) -> ControllerStats:
    """Serve ``tubempc/<fleet_prefix>*/state`` (or exactly ``robots``) until stopped.

    ``spec``: the run (a :class:`~tubempc.loop.spec.RunSpec`; a robot
    :class:`~tubempc.scenario.Scenario`), or ``None``: the run the plant announces
    (:func:`await_run`). ``options`` (or its fields as keywords): :class:`ControllerOptions`.
    The subscriptions: :func:`_subscribe`; the loop: :meth:`_Serving.run` (a tick's burst
    gathered by :func:`_drain`, every batch down one path, :meth:`_Serving.serve`)."""
    opt = options if options is not None else ControllerOptions(**kw)
    spec = kinds.as_spec(spec) if spec is not None else None
    if spec is not None:
        spec.check_controller(opt.controller or spec.controllers[0])
    stats = ControllerStats()
    # Hand the interpreter lock over faster between Zenoh's callback thread and this loop:
    # the default 5 ms switch interval shows in the loop latency's tail.
    with _switch_interval(opt.switch_interval_s), bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        log = EventLog(session, opt.service)
        spec, controller, announced = _the_run(session, spec, opt, log, stop)
        artefact = None
        if spec.needs_design(controller):
            artefact = fetch_artefact(session, spec, cache=opt.artefact_cache,
                                      timeout_s=opt.design_timeout_s, stop=stop, log=log,
                                      stats=stats)  # fmt: skip
            stats.design_hash = artefact.content_hash
        intake, subs = _subscribe(session, opt)
        # A known fleet gets its per-robot controllers before the plant can see this service
        # (building one takes ~25 ms: 100 of them at the first state would miss periods).
        ready_made = {r: spec.make_controller(controller, artefact) for r in opt.robots or ()}
        serving = _Serving(session, opt.service, spec, controller, artefact, stats, log,
                           ready_made=ready_made, min_batch=opt.min_batch,
                           diag_every=opt.diag_every, burst_part=opt.burst_part)  # fmt: skip
        serving.prepare(list(ready_made.values()))
        if announced is not None:
            serving.sess.announce(announced)
        plant_watch = bus.watch_alive(session, PLANT_ALIVE, serving.on_plant_alive,
                                      history=False)  # fmt: skip
        token = declare_ready(session, opt.service)
        serving.started(controller)
        if ready_event is not None:
            ready_event.set()
        try:
            serving.run(intake, stop, Heartbeat(session, opt.service), opt)
        finally:
            bus.close(plant_watch, *subs)
            stats.dropped_samples = intake.dropped
            serving.report_lost_plants()
            serving.report_rejections(force=True)
            log("stopped", json.dumps(stats.__dict__))
            bus.close(token)
            time.sleep(0.05)
    return stats
