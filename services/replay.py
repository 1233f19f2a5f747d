"""Replay a recording: publish it back onto Zenoh, or rerun its controller offline (``--check``).

Publishing sends each recorded payload, byte for byte, on its original key with that key's QoS
(:func:`services.bus.declare_publisher`), at the recorded pace (log times relative to the first
message, divided by ``speed``) or as fast as possible. ``topics`` (key-expression patterns)
selects channels: ``--topics 'tubempc/*/state'`` replays only the plant's states, so a
controller started against the same router (with ``--artefact design.json``: the design
queryable is not in a recording) answers them again.

``check`` needs no Zenoh: it rebuilds the controller the run used (the scenario from the
recorded RunInfo, the controller name from the controller's "started" event, the design from
the artefact given (``--artefact``; an error if it is not a readable artefact file), else
the artefact file next to the recording when its hash matches the commands', else
:func:`tubempc.robot.design.design_for`) and steps it on the recorded states as the controller
service did (a fresh controller per robot, reset where steps were skipped or the service
restarted), then reports the largest difference from the recorded commands. For a lockstep run
on the same code it is 0.0: the commands are reproduced bit for bit.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from tubempc import kinds
from tubempc.analysis.load import RunLog, check_recording, load, topic_matches
from tubempc.artefact import load as load_artefact
from tubempc.controllers.fleet import FleetStepper
from tubempc.errors import ArtefactError, MessageError, RecordingError
from tubempc.loop import ControllerSession, ControllerStats
from tubempc.wire import keys
from tubempc.wire.recording import INVALID_TOPIC, read_messages

from . import bus

__all__ = ["ReplayStats", "check", "main", "select_messages"]


@dataclass
class ReplayStats:
    published: int = 0
    skipped_topics: list = field(default_factory=list)
    channels: dict = field(default_factory=dict)
    duration_s: float = 0.0
    recorded_span_s: float = 0.0
    max_lag_ms: float = 0.0
    matched: bool = False
    complete: bool = True
    read_error: str | None = None


def select_messages(path, topics=None) -> tuple[list, list[str], object]:
    """The recorded messages to publish (file order), the topics left out, and the read report.

    Left out: topics not matching ``topics``, the ``/_invalid`` channel and topics that are
    not tubempc keys with a QoS (nothing may be published there).
    """
    it = read_messages(check_recording(path))
    chosen, skipped = [], set()
    for rec in it:
        if not topic_matches(rec.topic, topics):
            continue
        if rec.topic == INVALID_TOPIC:
            skipped.add(rec.topic)
            continue
        try:
            keys.kind_of(rec.topic)
        except MessageError:
            skipped.add(rec.topic)
            continue
        chosen.append(rec)
    return chosen, sorted(skipped), it.report


def main(
    conf,
    path,
    *,
    speed: float = 1.0,
    fast: bool = False,
    topics=None,
    wait_subscribers_s: float = 2.0,
    stop_event: threading.Event | None = None,
) -> ReplayStats:
    """Publish the recording at ``path`` onto the Zenoh session opened from ``conf``.

    Waits up to ``wait_subscribers_s`` for a subscriber to match one of the publishers (a
    publication with nobody listening is lost), then publishes with the recorded timing
    (``speed`` times faster) or, with ``fast``, without waiting.
    """
    if not fast and not speed > 0:
        raise ValueError(f"speed must be positive, got {speed!r}")
    msgs, skipped, report = select_messages(path, topics)
    stats = ReplayStats(skipped_topics=skipped, complete=report.complete, read_error=report.error)
    if not msgs:
        return stats
    t_first = msgs[0].log_time_ns
    stats.recorded_span_s = (max(r.log_time_ns for r in msgs) - t_first) * 1e-9
    with bus.open_session(conf) as session:
        stop = stop_event if stop_event is not None else bus.install_stop_handler()
        pubs = {}
        for rec in msgs:
            if rec.topic not in pubs:
                pubs[rec.topic] = bus.declare_publisher(session, rec.topic)
        deadline = time.monotonic() + max(0.0, wait_subscribers_s)
        while not stop.is_set() and time.monotonic() < deadline:
            if any(bus.has_subscribers(p) for p in pubs.values()):
                stats.matched = True
                stop.wait(0.05)  # let the routes settle
                break
            stop.wait(0.02)
        t0 = time.monotonic()
        for rec in msgs:
            if stop.is_set():
                break
            if not fast:
                due = t0 + max(0, rec.log_time_ns - t_first) * 1e-9 / speed
                delay = due - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                else:
                    stats.max_lag_ms = max(stats.max_lag_ms, -delay * 1e3)
            bus.put_bytes(pubs[rec.topic], rec.data)
            stats.published += 1
            stats.channels[rec.topic] = stats.channels.get(rec.topic, 0) + 1
        stats.duration_s = time.monotonic() - t0
        time.sleep(0.1)  # let the last samples leave before the session closes
        bus.close(*pubs.values())
    return stats



# ---------------------------------------------------------------------------------------------
# --check: rerun the controller offline


def _given_artefact(artefact_path):
    """The artefact at ``artefact_path`` (given with ``--artefact``): :class:`ArtefactError`
    if it is not a readable artefact file (missing, a directory, unreadable or invalid)."""
    p = Path(artefact_path)
    if not p.exists():
        raise ArtefactError(f"--artefact {p}: no such file")
    if not p.is_file():
        raise ArtefactError(f"--artefact {p}: not a file")
    try:
        return load_artefact(p)
    except (ArtefactError, OSError, ValueError) as exc:
        raise ArtefactError(f"cannot use the artefact {p}: {exc}") from exc


def _artefact_for(run: RunLog, artefact_path=None):
    """The design artefact the run used: ``(artefact, where it came from)``.

    A given ``artefact_path`` is used as it is (:class:`ArtefactError` if it is not a readable
    artefact file); else the ``design.json`` beside the recording if its hash is the
    commands', else :func:`tubempc.robot.design.design_for`.
    """
    if artefact_path:
        return _given_artefact(artefact_path), str(artefact_path)
    want = run.design_hash
    p = Path(run.path).with_name("design.json")
    if p.is_file():
        try:
            art = load_artefact(p)
        except (ArtefactError, OSError, ValueError):
            art = None
        if art is not None and (not want or art.content_hash == want):
            return art, str(p)
    art, _cached = run.spec.design()
    return art, f"the {run.spec.noun}'s design (cache)"


def check(path, *, artefact: str | None = None, controller: str | None = None,
          run: RunLog | None = None) -> dict:  # fmt: skip
    """Rerun the recorded run's controller on its recorded states; compare with its commands.

    Returns a JSON-able dict: ``max_abs_diff`` (the largest absolute difference over V, u and e
    of every robot and step), per robot ``max_abs_diff_<q>`` of each quantity the run's kind
    compares (:meth:`~tubempc.loop.spec.RunSpec.compare`: the robot's ``V``, ``u``, ``e``; a
    system's ``u``), ``steps``, the step of the largest difference and the steps where the
    controller was reset; plus the controller name, the artefact used and whether its hash is
    the one in the commands. ``run``: the recording already read (``RunLog``), e.g. told
    the system of a plant of one's own that announced none (``replay --check --system``).
    """

    # a bad --artefact is an error (never silently replaced), whichever controller runs
    given = _given_artefact(artefact) if artefact else None
    if run is None:  # (given: the recording already read, and told what it ran)
        run = load(check_recording(path))
    if not run.described:
        raise RecordingError(f"{path}: no run info, so the scenario to rerun is unknown")
    spec = run.spec
    name = controller or run.controller
    if name not in spec.controllers:
        if name in {c for k in kinds.names() for c in kinds.named(k).controllers}:
            raise RecordingError(
                f"{path}: a {spec.noun}'s run is replayed with {' or '.join(spec.controllers)}"
            )
        raise RecordingError(
            f"{path}: the controller's 'started' event is missing (controller {name!r}); "
            f"give --controller {{{','.join(spec.controllers)}}}"
        )
    if not spec.needs_design(name):
        art, source = None, f"none ({name})"
    elif given is not None:
        art, source = given, str(artefact)
    else:
        art, source = _artefact_for(run)
    out: dict = {
        "recording": str(path),
        "complete": run.report.complete,
        "controller": name,
        spec.noun: spec.name,
        "artefact": source,
        "design_hash_matches": art is None or not run.design_hash
        or art.content_hash == run.design_hash,
        "robots": {},
    }  # fmt: skip
    worst = 0.0
    for robot in sorted(run.robots):
        log = run.robots[robot]
        states = {}
        for s in log.states:
            states.setdefault(s.k, s)
        cmds = {}
        for c in log.commands:
            cmds.setdefault(c.k, c)
        # The service's own rules (tubempc.loop.ControllerSession): a gap between answered
        # steps resets the nominal state; a command whose seq is 0 after the first is from a
        # restarted controller process, which served the robot afresh.
        sess = ControllerSession(spec, lambda: spec.make_controller(name, art),
                                 ControllerStats())  # fmt: skip
        stepper = FleetStepper()
        resets, n = [], 0
        worst_of: dict[str, float] = {}
        worst_k, worst_here = None, 0.0
        for k in sorted(cmds):
            st, rec = states.get(k), cmds[k]
            if st is None:
                continue  # the state was lost on the way to the recorder
            before = sess.stats.resets
            if rec.seq == 0 and n:
                sess.forget(robot)
            batch = sess.plan({robot: st})  # a batch of one, as the service steps it
            for _agent, _st, e in batch.errors:
                raise e
            if n and (sess.stats.resets > before or rec.seq == 0):
                resets.append(k)
            [(_, cmd)] = batch.step(stepper).items()
            again = sess.command(robot, st, cmd, 0)
            diffs = spec.compare(again, rec, cmd)  # the kind's quantities (V, u, e; or u)
            if max(diffs.values(), default=0.0) > worst_here:
                worst_k, worst_here = k, max(diffs.values())
            for q, d in diffs.items():
                worst_of[q] = max(worst_of.get(q, 0.0), d)
            n += 1
        out["robots"][robot] = {
            "steps": n,
            **{f"max_abs_diff_{q}": d for q, d in worst_of.items()},
            "worst_step": worst_k,
            "resets": resets,
        }
        worst = max(worst, *worst_of.values(), 0.0)
    out["max_abs_diff"] = worst
    return out
