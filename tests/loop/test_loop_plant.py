"""Tests of tubempc.loop.plant: which command a plant applies, and what it does without one.
No network: commands are encoded as a controller sends them and put as the callback does."""

from __future__ import annotations

import numpy as np
import pytest

from tubempc.loop.plant import CommandInbox, CommandPolicy
from tubempc.wire import keys
from tubempc.wire import messages as m


def _cmd(k, V=(0.5, 0.4), run="abcd", robot="r0", design="ab"):
    msg = m.Command(robot=robot, seq=k, stamp_ns=1, k=k, V=np.array(V), u=np.zeros(2),
                    e=np.zeros(3), status="ok", step_time_ms=0.1, design_hash=design, run=run)
    return keys.cmd(robot), m.encode(msg)


def test_the_command_of_the_step_in_progress_is_applied_once():
    inbox = CommandInbox(["r0"], run="abcd")
    inbox.begin(0)
    inbox.put(*_cmd(0))
    inbox.put(*_cmd(0))  # a duplicate: kept once
    cmd = inbox.take("r0", 0)
    assert cmd is not None and cmd.k == 0
    assert inbox.take("r0", 0) is None
    inbox.put(*_cmd(0))  # late: its step is decided
    invalid, stale, future, _ = inbox.counts()
    assert (invalid, stale, future) == (0, 2, 0)


def test_future_foreign_invalid_and_conflicting_commands():
    inbox = CommandInbox(["r0"], run="abcd")
    inbox.begin(3)
    inbox.put(*_cmd(7))  # a step not yet published
    inbox.put(*_cmd(3, run="ffff"))  # another run's
    inbox.put(keys.cmd("r0"), _cmd(3, robot="r1")[1])  # r1's command on r0's key
    inbox.put(*_cmd(3, V=(0.1, 0.1)))
    inbox.put(*_cmd(3, V=(0.9, 0.9)))  # a different second command for step 3
    assert inbox.take("r0", 3).V[0] == pytest.approx(0.1)  # the first is kept
    invalid, stale, future, _ = inbox.counts()
    assert (invalid, stale, future, inbox.foreign) == (1, 1, 1, 1)
    assert inbox.take_conflicts() == [("r0", 3)] and inbox.take_conflicts() == []


def test_lockstep_stops_at_once_and_resumes_with_a_command():
    pol = CommandPolicy(["r0"], "lockstep")
    d = pol.decide("r0", None, np.array([0.5, 0.5]))
    assert d.action == "stop" and d.first_stop and np.all(d.V == 0)
    d = pol.decide("r0", None, np.zeros(2))
    assert d.action == "stop" and not d.first_stop and d.missed == 2
    cmd = m.decode(_cmd(2)[1], m.Command)
    d = pol.decide("r0", cmd, np.zeros(2))
    assert d.action == "apply" and np.allclose(d.V, [0.5, 0.4]) and not pol.stopped["r0"]


def test_realtime_holds_until_the_watchdog_then_stops():
    pol = CommandPolicy(["r0"], "realtime", watchdog_periods=3)
    last = np.array([0.7, 0.6])
    actions = [pol.decide("r0", None, last).action for _ in range(4)]
    assert actions == ["hold", "hold", "stop", "stop"]
    assert np.allclose(CommandPolicy(["r0"], "realtime").decide("r0", None, last).V, last)
    with pytest.raises(ValueError, match="clock"):
        CommandPolicy(["r0"], "sundial")


def test_the_run_is_bound_to_the_design_of_its_first_command():
    """finding 8 of the second trust round: a peer with a controller's credentials and
    another design pre-empted the real controller's commands for 5 steps. The run's design is
    that of its first command applied; commands of another design are refused, however early
    they come, and each such design is reported once."""
    inbox = CommandInbox(["r0", "r1"], run="abcd")
    inbox.begin(0)
    inbox.put(*_cmd(0, design="ab"))
    inbox.put(*_cmd(0, design="cd", robot="r1"))  # waiting before the design was bound
    assert inbox.take("r0", 0).design_hash == "ab" and inbox.design == "ab"
    assert inbox.take("r1", 0) is None and inbox.other_design == 1
    for k in range(1, 6):
        inbox.begin(k)
        inbox.put(*_cmd(k, V=(0.0, 2.0), design="ff"))  # first, and of another design
        inbox.put(*_cmd(k, design="ab"))
        assert np.allclose(inbox.take("r0", k).V, [0.5, 0.4])
    assert inbox.other_design == 6 and inbox.take_conflicts() == []
    assert inbox.take_designs() == ["cd", "ff"] and inbox.take_designs() == []


def test_the_watchdog_stops_a_stream_that_misses_two_periods_in_three():
    """finding 2: a stream that lost two periods in three (the third state reset the count
    of misses in a row) held stale set-points for 70-90 of 175 steps and never stopped. Half
    of a window missed stops the robot; an occasional miss still only holds."""
    pol = CommandPolicy(["r0"], "realtime", watchdog_periods=3)
    cmd = m.decode(_cmd(0)[1], m.Command)
    last = np.array([0.7, 0.6])
    actions = [pol.decide("r0", cmd if i % 3 == 2 else None, last).action for i in range(30)]
    held = actions.count("hold")
    assert "stop" in actions[:12] and held <= 5, actions
    # after the window: never two misses held in a row once half the window was missed
    pol = CommandPolicy(["r0"], "realtime", watchdog_periods=3)
    actions = [pol.decide("r0", None if i % 10 == 9 else cmd, last).action for i in range(60)]
    assert actions.count("stop") == 0 and actions.count("hold") == 6
    with pytest.raises(ValueError, match="window"):
        CommandPolicy(["r0"], "realtime", watchdog_window=0)


def test_rejection_reports_are_throttled_and_only_on_change():
    from tubempc.loop import RejectionReport

    now = [0.0]
    rep = RejectionReport(0.5, clock=lambda: now[0])
    assert not rep.update((0, 0))  # nothing refused yet
    assert rep.update((2, 0)) and rep.new == 2 and rep.previous == (0, 0)
    now[0] = 0.1
    assert not rep.update((3, 0))  # within the interval
    assert rep.update((3, 0), force=True) and rep.new == 1  # (at the end of a run)
    now[0] = 1.0
    assert not rep.update((3, 0))  # unchanged
    assert rep.update((3, 4)) and rep.new == 4 and rep.previous == (3, 0)


def test_sequence_gaps_count_the_missing_and_the_reordered():
    from tubempc.loop.intake import SequenceGaps

    s = SequenceGaps()
    for key, seq in [("a", 0), ("a", 1), ("a", 4), ("b", 7), ("a", 3), ("a", 5), ("b", 7)]:
        s.observe(key, seq)
    assert s.gaps == {"a": 2} and s.total == 2  # a: 2 and 3 missed when 4 came
    assert s.regressions == 2 and s.last == {"a": 5, "b": 7}  # a's 3 after 4, b's 7 again
