"""Tests of tubempc.loop.ControllerSession: the controller side of the loop, in one process.

No router, no processes: states are encoded as the plant sends them and fed to the session as
the controller service does; the oracle for the commands is the in-process controller itself.
"""

from __future__ import annotations

import numpy as np
import pytest

from tubempc.controllers import make_controller
from tubempc.controllers.fleet import FleetStepper
from tubempc.kinds.robot import RobotSpec
from tubempc.loop import ControllerSession, ControllerStats
from tubempc.robot.design import design_for
from tubempc.scenario import build_reference, load_scenario
from tubempc.wire import keys
from tubempc.wire import messages as m


@pytest.fixture(scope="module")
def setup():
    sc = load_scenario("smoke")
    art, _ = design_for(sc)
    return sc, art, build_reference(sc)


def _session(setup, **kw):
    sc, art, ref = setup
    built = []

    def make():
        c = make_controller("online", sc, art)
        built.append(c)
        return c

    stats = ControllerStats(design_hash=art.content_hash)
    return ControllerSession(RobotSpec(sc), make, stats, **kw), stats, built


def _state(ref, k, seq=None, robot="r0", **kw):
    pose = ref.pose[min(k, len(ref.pose) - 1)] + np.array([0.01, -0.01, 0.0])
    msg = m.State(robot=robot, seq=k if seq is None else seq, stamp_ns=1000 + k, k=k, t=0.35 * k,
                  pose=pose, slip_measured=np.array([0.1, 0.1]), V_applied=np.zeros(2),
                  status=kw.pop("status", "ok"), **kw)  # fmt: skip
    return keys.state(robot), m.encode(msg)


def _answer(sess, newest):
    """The service's one path (plan, step as a batch — here of one —, answer): what it
    publishes, as ``[(command, diagnostics)]``."""
    batch = sess.plan(newest)
    cmds, diags, errors = sess.answer(batch, batch.step(FleetStepper()), 5)
    assert not errors and len(cmds) == len(diags)
    return [(c, d) for (_, c), (_, d) in zip(cmds, diags)]


def test_commands_are_the_in_process_controller_s(setup):
    sc, art, ref = setup
    sess, stats, _ = _session(setup)
    oracle = make_controller("online", sc, art)
    from tubempc.controllers.base import Observation

    for k in range(6):
        newest = {}
        sess.take(*_state(ref, k), newest)
        [(cmd, diag)] = _answer(sess, newest)
        st = m.decode(_state(ref, k)[1], m.State)
        want = oracle.step(Observation(k=k, t=st.t, pose=st.pose, slip_measured=st.slip_measured,
                                       ref=ref.window(k, oracle.horizon)))  # fmt: skip
        np.testing.assert_array_equal(cmd.V, np.clip(want.V, -m.MAX_SET_POINT, m.MAX_SET_POINT))
        assert cmd.k == diag.k == k and cmd.seq == diag.seq == k
        assert cmd.design_hash == art.content_hash
        assert diag.nominal_plan.size == 3 * (oracle.horizon + 1)
    assert stats.robots_started == 1 and stats.resets == 0
    assert [kind for kind, _ in sess.drain_events()] == ["serving"]


def test_duplicates_reordered_and_superseded_states_are_skipped(setup):
    _, _, ref = setup
    sess, stats, _ = _session(setup)
    newest = {}
    for k in (0, 1, 2):
        sess.take(*_state(ref, k), newest)
    assert newest["r0"].k == 2 and stats.skipped_states == 2  # only the newest of a burst
    _answer(sess, newest)
    newest = {}
    sess.take(*_state(ref, 2), newest)  # a duplicate
    sess.take(*_state(ref, 1), newest)  # a delayed one
    assert newest == {} and stats.skipped_states == 4


def test_a_gap_resets_the_nominal_state_and_a_new_run_starts_afresh(setup):
    _, _, ref = setup
    sess, stats, built = _session(setup)
    for k in (0, 1):
        newest = {}
        sess.take(*_state(ref, k), newest)
        _answer(sess, newest)
    newest = {}
    sess.take(*_state(ref, 4), newest)  # states 2 and 3 were lost
    _answer(sess, newest)
    assert stats.resets == 1 and len(built) == 1
    newest = {}
    sess.take(*_state(ref, 0, seq=0), newest)  # the plant started a new run
    assert stats.resets == 2 and len(built) == 2 and newest["r0"].k == 0
    assert "new_run" in [kind for kind, _ in sess.drain_events()]


@pytest.mark.parametrize(
    "payload_of, field",
    [
        (lambda ref: (keys.state("r1"), _state(ref, 0)[1]), "robot"),  # another robot's key
        (lambda ref: (keys.state("r0"), b"\x00\x01"), "payload"),
        (lambda ref: _state(ref, 10**6), "k"),  # far beyond the run
    ],
)
def test_bad_states_are_refused_and_counted(setup, payload_of, field):
    _, _, ref = setup
    sess, stats, built = _session(setup)
    newest = {}
    sess.take(*payload_of(ref), newest)
    assert newest == {} and stats.invalid_states == 1 and not built
    assert field in sess.last_error


def test_a_non_finite_answer_sends_no_command(setup):
    _, _, ref = setup
    sess, _, _ = _session(setup)
    newest = {}
    sess.take(*_state(ref, 0), newest)
    batch = sess.plan(newest)
    assert batch.first == ["r0"]
    st, ctrl = batch.states[0], batch.controllers[0]
    cmd = ctrl.step(batch.observations[0])
    import dataclasses

    bad = dataclasses.replace(cmd, V=np.array([np.nan, 0.0]))
    with pytest.raises(FloatingPointError):
        sess.command("r0", st, bad, 1)
    with pytest.raises(RuntimeError, match="solver"):
        sess.command("r0", st, RuntimeError("solver"), 1)
    assert sess.command("r0", st, cmd, 1).seq == 0  # no sequence number was used by the failures


# ---------------------------------------------------------------------------- one run per agent
RUN_A, RUN_B, RUN_C, RUN_X = "a" * 16, "b" * 16, "c" * 16, "f" * 16


def _announcement(sess, run, description=None):
    info = m.RunInfo(seq=0, stamp_ns=1, scenario=description or sess.spec.describe(),
                     robots=("r0",), clock="realtime", run=run)  # fmt: skip
    return m.encode(info)


def _serve(sess, *states):
    newest = {}
    for st in states:
        sess.take(*st, newest)
    return _answer(sess, newest) if newest else []


def test_a_forged_restart_of_the_same_run_moves_nothing(setup):
    """finding 2 of the second trust round: a `k = 0, seq = 0` state (what a restarting plant
    sent) of the run being served is no restart: it is an old state, skipped; the real
    stream's next steps are answered as before, with no reset."""
    _, _, ref = setup
    sess, stats, built = _session(setup)
    assert sess.announce(_announcement(sess, RUN_A))
    for k in range(5):
        _serve(sess, _state(ref, k, run=RUN_A))
    for k in range(5, 20):
        forged = _state(ref, 0, seq=0, run=RUN_A)
        answered = _serve(sess, forged, _state(ref, k, run=RUN_A))
        assert [c.k for c, _ in answered] == [k]
    assert stats.resets == 0 and len(built) == 1 and sess.gate.last("r0") == 19
    assert "new_run" not in [kind for kind, _ in sess.drain_events()]


def test_states_of_another_run_are_refused_and_never_move_the_step(setup):
    _, _, ref = setup
    sess, stats, built = _session(setup)
    assert sess.announce(_announcement(sess, RUN_A))
    for k in range(3):
        _serve(sess, _state(ref, k, run=RUN_A))
    for k in (0, 1, 2, 3, 60, 61, 62):  # a stale simulator: its own run, any step
        assert _serve(sess, _state(ref, k, seq=k, run=RUN_X)) == []
    assert stats.foreign_states == 7 and stats.resets == 0 and len(built) == 1
    assert sess.gate.last("r0") == 2
    [(c, _)] = _serve(sess, _state(ref, 3, run=RUN_A))
    assert c.k == 3
    events = sess.drain_events()
    assert [kind for kind, _ in events].count("conflict") == 1  # one event per foreign run
    assert RUN_X in sess.last_error


def test_a_restarted_plant_announces_a_new_run_and_is_served_afresh(setup):
    _, _, ref = setup
    sess, stats, built = _session(setup)
    assert sess.announce(_announcement(sess, RUN_A))
    for k in range(4):
        _serve(sess, _state(ref, k, run=RUN_A))
    # the new run's first state before its announcement (they travel apart): held, nothing
    # moved; the announcement takes it, and it is answered
    assert _serve(sess, _state(ref, 0, seq=0, run=RUN_B)) == []
    assert stats.foreign_states == 1 and stats.resets == 0 and sess.gate.last("r0") == 3
    newest = {}
    assert sess.announce(_announcement(sess, RUN_B), newest)
    [(c, _)] = _answer(sess, newest)
    assert c.k == 0 and stats.resets == 1 and len(built) == 2 and stats.released_states == 1
    assert "conflict" not in [kind for kind, _ in sess.drain_events()]
    # a late state of the old run: refused (the run announced last is the one served)
    assert _serve(sess, _state(ref, 4, run=RUN_A)) == [] and stats.foreign_states == 2
    [(c, _)] = _serve(sess, _state(ref, 1, run=RUN_B))
    assert c.k == 1


def test_a_held_state_of_a_run_never_announced_is_foreign_once_the_served_run_goes_on(setup):
    """The hold is no way in: a state of an unannounced run, held, is dropped as foreign (one
    conflict event) by the next state of the agent's own run, or by a state of yet another
    run; announcing a run afterwards takes nothing of what was dropped."""
    _, _, ref = setup
    sess, stats, built = _session(setup)
    assert sess.announce(_announcement(sess, RUN_A))
    _serve(sess, _state(ref, 0, run=RUN_A))
    assert _serve(sess, _state(ref, 0, seq=0, run=RUN_X)) == []
    [(c, _)] = _serve(sess, _state(ref, 1, run=RUN_A))  # the served run goes on
    assert c.k == 1 and [k for k, _ in sess.drain_events()].count("conflict") == 1
    newest = {}
    assert sess.announce(_announcement(sess, RUN_X), newest) and newest == {}
    assert stats.released_states == 0 and stats.resets == 0 and len(built) == 1
    # yet another run replaces a held one: the first is foreign for good
    assert _serve(sess, _state(ref, 0, seq=0, run=RUN_B)) == []
    assert _serve(sess, _state(ref, 0, seq=0, run=RUN_C)) == []
    assert [k for k, _ in sess.drain_events()].count("conflict") == 1
    assert sess.announce(_announcement(sess, RUN_B), newest) and newest == {}
    assert stats.foreign_states == 3 and sess.gate.last("r0") == 1


def test_an_announcement_of_another_run_or_without_a_nonce_is_refused(setup):
    _, _, ref = setup
    sess, stats, _ = _session(setup)
    other = {**sess.spec.describe(), "seed": 12345}
    assert not sess.announce(_announcement(sess, RUN_B, other))
    assert not sess.announce(b"\x01\x02")
    bare = m.RunInfo(seq=0, stamp_ns=1, scenario=sess.spec.describe(), robots=("r0",),
                     clock="realtime")  # fmt: skip
    assert not sess.announce(m.encode(bare))
    assert stats.refused_announcements == 3 and stats.run_announcements == 0
    # nothing announced: the first run seen binds
    _serve(sess, _state(ref, 0, run=RUN_A))
    assert _serve(sess, _state(ref, 1, run=RUN_B)) == [] and stats.foreign_states == 1


def test_a_plant_that_sets_no_nonce_still_restarts_by_k_0(setup):
    """States without a run nonce (wire version 1, a plant of one's own): a new run is a
    `k = 0, seq = 0` state, as before."""
    _, _, ref = setup
    sess, stats, built = _session(setup)
    for k in range(3):
        _serve(sess, _state(ref, k))
    _serve(sess, _state(ref, 0, seq=0))
    assert stats.resets == 1 and len(built) == 2
