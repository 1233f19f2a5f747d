"""A fleet's burst down the service's one path, batched from the states' columns, against the
same batch built from the robots' observations and against every robot stepped alone by its
own controller (the oracles).

The path (``ControllerSession.take`` / ``plan`` / ``answer``, ``Batch.step`` with a
``FleetStepper``, ``BatchTubeMPC.step_columns``; its messages go through the one codec,
``messages.encode`` / ``decode``) must keep the same states, refuse the same payloads with the
same errors, give the same commands (the same stacked solutions: equal, the same bytes
wherever they are deterministic; robot by robot: to the QP tolerance). No timing is asserted.
"""

from __future__ import annotations

import numpy as np
import pytest

from tubempc.bench import burst as bench_burst
from tubempc.bench import floors
from tubempc.controllers import make_controller
from tubempc.controllers.fleet import FleetStepper
from tubempc.controllers.robot import tube_config
from tubempc.kinds.robot import RobotSpec
from tubempc.loop import ControllerSession, ControllerStats
from tubempc.robot.design import design_for
from tubempc.robot.error import A_matrix
from tubempc.scenario import build_reference, load_scenario
from tubempc.tube_mpc import BatchTubeMPC, OnlineTubeMPC
from tubempc.wire import keys
from tubempc.wire import messages as m


@pytest.fixture(scope="module")
def robot():
    sc = load_scenario("challenging")
    art, _ = design_for(sc)
    return sc, art, build_reference(sc)


def _state(ref, robot, k, seq, rng, **kw):
    i = min(k, len(ref.pose) - 1)
    return m.State(
        robot=robot, seq=seq, stamp_ns=10_000 + seq, k=k, t=0.35 * k,
        pose=ref.pose[i] + rng.normal(0, 0.01, 3), slip_measured=rng.uniform(0.0, 0.2, 2),
        V_applied=np.array([ref.v_r[i], ref.v_l[i]]), status=kw.pop("status", "ok"), **kw,
    )  # fmt: skip


# ------------------------------------------------------------------------------------ steps
def test_step_columns_conclude_as_step_does(robot, rng):
    sc, art, _ = robot
    cfg = tube_config(sc, art)
    batch, twin = BatchTubeMPC(cfg), BatchTubeMPC(cfg)  # (each its own stacks, warm starts)
    M, N = 12, cfg.N
    one = [OnlineTubeMPC(cfg) for _ in range(M)]
    cols_ctrls = [OnlineTubeMPC(cfg) for _ in range(M)]
    helper = make_controller("online", sc, art)
    for rep in range(3):
        vr, vl = rng.uniform(0.1, 1.4, (M, N)), rng.uniform(0.1, 1.4, (M, N))
        slip = rng.uniform(0.0, 0.1, (M, 2))
        A = np.stack([A_matrix(vr[j], vl[j], slip[j], sc.robot.Ts, sc.robot.b) for j in range(M)])
        hu = np.stack([helper.input_offsets(vr[j], vl[j], slip[j]) for j in range(M)])
        x = rng.uniform(-1, 1, (M, 3)) * 0.05
        x[3] = [0.49, 0.49, 0.3]  # infeasible: a fallback, on the per-system path
        x[5, 0] = np.nan  # non-finite: the safe stop
        res = batch.step(one, x, A, hu)
        cols = twin.step_columns(cols_ctrls, x, A, hu)
        assert 3 in cols.results and 5 in cols.results
        # (the first time, robot 3 fails the whole stack: every robot is solved alone; then
        # it is solved alone for a while and the others are concluded together)
        assert len(cols.index) == (0 if rep == 0 else M - 2)
        for p, j in enumerate(cols.index):
            r = res[j]
            assert r.status == "ok"
            np.testing.assert_array_equal(cols.u[p], r.u)
            np.testing.assert_array_equal(cols.x_nominal[p], r.x_nominal)
            np.testing.assert_array_equal(cols.hx[p], r.hx[-1])
            np.testing.assert_array_equal(cols.hu[p], r.hu[-1])
            np.testing.assert_array_equal(cols.plan[p], r.qp.x)
        for j, r in cols.results.items():
            assert r.status == res[j].status
            np.testing.assert_allclose(r.u, res[j].u, atol=1e-9)
        for a, b in zip(one, cols_ctrls):  # the controllers' own state moved alike
            assert a.counters == b.counters
            for name in ("_x_nom", "_plan", "_plan_x"):
                va, vb = getattr(a, name), getattr(b, name)
                assert (va is None) == (vb is None)
                if va is not None:
                    np.testing.assert_array_equal(va, vb)


# ------------------------------------------------------------------------------------ session
def _paths(robot, robots, diag_every=1):
    sc, art, ref = robot
    out = []
    for _ in range(3):
        ready = {r: make_controller("online", sc, art) for r in robots}
        stats = ControllerStats(design_hash=art.content_hash)
        sess = ControllerSession(RobotSpec(sc), lambda: make_controller("online", sc, art),
                                 stats, ready_made=ready)  # fmt: skip
        out.append((sess, stats, FleetStepper(min_batch=4)))
    return out


def _alone(sess, items, stamp):
    """Each robot's controller stepped on its own on its observation (``spec.observation``),
    its messages built one by one."""
    newest: dict = {}
    for key, payload in items:
        sess.take(key, payload, newest)
    batch = sess.plan(newest)
    cmds, diags = {}, {}
    for robot, st, ctrl in zip(batch.agents, batch.states, batch.controllers):
        try:
            ans = ctrl.step(sess.spec.observation(st, ctrl.horizon))
            command = sess.command(robot, st, ans, stamp)
        except Exception:  # noqa: BLE001 - no command, as the service
            continue
        cmds[robot] = m.encode(command)
        diags[robot] = m.encode(sess.diagnostics(robot, st, ans, command))
    return cmds, diags


def _from_observations(sess, stepper, items, stamp):
    """The batch built from the robots' observations (``inputs_of``), not from the states'
    columns (``spec.inputs``): the same stacked solutions, so the same bytes."""
    newest: dict = {}
    for key, payload in items:
        sess.take(key, payload, newest)
    batch = sess.plan(newest)
    obs = [batch.observations[j] for j in range(len(batch))]
    answers = stepper.step(batch.controllers, obs)
    cmds, diags, _ = sess.answer(batch, answers, stamp)
    return ({r: m.encode(c) for r, c in cmds}, {r: m.encode(d) for r, d in diags})


def _served(sess, stepper, items, stamp, diag_every=1):
    newest: dict = {}
    for key, payload in items:
        sess.take(key, payload, newest)
    batch = sess.plan(newest)
    answers = batch.step(stepper)
    assert answers.blocks, "the burst was batched"
    cmds, diags, _ = sess.answer(batch, answers, stamp, diag_every=diag_every)
    return ({r: m.encode(c) for r, c in cmds}, {r: m.encode(d) for r, d in diags})


def _untimed(payload: bytes, cls):
    """The payload with its time fields (wall times, not deterministic) zeroed."""
    msg = m.decode(payload, cls)
    if cls is m.Command:
        fields = {"step_time_ms": 0.0}
    else:
        fields = {"qp_time_ms": 0.0, "tube_time_ms": 0.0}
    return m.encode(m.replace(msg, **fields))


def test_a_batched_burst_answers_as_every_robot_alone(robot, rng):
    """Same bursts to two sessions (duplicates, a reordered state, a foreign key, a bad
    payload, a new run, a gap, a done state): the same counts, the same commands and
    diagnostics byte for byte outside their time fields."""
    _, _, ref = robot
    robots = [f"r{j}" for j in range(10)]
    (s1, st1, f1), (s2, st2, f2), (s3, st3, _) = _paths(robot, robots)
    k = {r: 7 * j for j, r in enumerate(robots)}
    seq = dict.fromkeys(robots, 0)
    for tick in range(6):
        items = []
        for r in robots:
            if tick == 3 and r == "r2":
                k[r] += 2  # a gap: the nominal state is reset
            st = _state(ref, r, k[r], seq[r], rng)
            items.append((keys.state(r), m.encode(st)))
            k[r] += 1
            seq[r] += 1
        items.append(items[0])  # a duplicate
        if tick == 4:  # a new plant run of r1 (k and seq back at 0)
            items.append((keys.state("r1"), m.encode(_state(ref, "r1", 0, 0, rng))))
        items.append((keys.state("r9"), items[1][1]))  # r1's state on r9's key: refused
        items.append((keys.state("r3"), b"\x80"))  # not a State
        if tick == 2:  # a delayed state of r4: skipped
            items.append((keys.state("r4"), m.encode(_state(ref, "r4", k["r4"] - 3, 0, rng))))
        if tick == 5:  # a done state: not answered
            done = _state(ref, "r5", k["r5"], 99, rng, status="done")
            items.append((keys.state("r5"), m.encode(done)))
        c1, d1 = _from_observations(s1, f1, items, 777)
        c2, d2 = _served(s2, f2, items, 777)
        c3, _ = _alone(s3, items, 777)
        assert set(c1) == set(c2) == set(c3) and set(d1) == set(d2)
        for r in c1:
            assert _untimed(c1[r], m.Command) == _untimed(c2[r], m.Command), r
            assert _untimed(d1[r], m.Diagnostics) == _untimed(d2[r], m.Diagnostics), r
            a, b = m.decode(c3[r], m.Command), m.decode(c2[r], m.Command)
            assert (a.k, a.seq, a.status) == (b.k, b.seq, b.status)
            np.testing.assert_allclose(b.V, a.V, atol=1e-7)  # alone: to the QP tolerance
            np.testing.assert_array_equal(b.e, a.e)
        assert st1 == st2 == st3
        assert s1.last_error == s2.last_error == s3.last_error
    assert st2.invalid_states > 0 and st2.skipped_states > 0 and st2.resets > 0


def test_diagnostics_are_decimated_by_sequence_number(robot, rng):
    _, _, ref = robot
    robots = [f"r{j}" for j in range(6)]
    (sess, stats, stepper), *_ = _paths(robot, robots)
    seen = []
    for tick in range(7):
        items = [(keys.state(r), m.encode(_state(ref, r, 5 * j + tick, tick, rng)))
                 for j, r in enumerate(robots)]  # fmt: skip
        cmds, diags = _served(sess, stepper, items, 1, diag_every=3)
        assert set(cmds) == set(robots)
        seen.append(sorted({m.decode(p, m.Diagnostics).seq for p in diags.values()}))
    assert seen == [[0], [], [], [3], [], [], [6]]


def test_the_burst_profile_runs(robot):
    out = bench_burst.run_burst_bench(robots=8, bursts=1)
    assert set(out["per_state_ms"]) == {"alone", "batched", "batched_diag_1_in_10"}
    for d in out["per_state_ms"].values():
        assert set(d) >= {*bench_burst.STAGES, "total", "piqp_solve"}
    same, compared = out["same_commands"].split("/")
    assert out["max_dV"] < 1e-6 and same == compared and int(compared) >= 8
    assert "| batched |" in bench_burst.format_burst_table(out)
    # the floors of the batched path's last tick: its 8 states, 8 commands, 8 diagnostics
    fl = out["floors"]
    assert fl["distinct"] == 24 and fl["messages"] >= floors.MIN_MESSAGES
    assert fl["by_type"] == dict.fromkeys(
        ("tubempc.Command", "tubempc.Diagnostics", "tubempc.State"), fl["messages"] // 3)
    assert fl["written_back"] == fl["messages"]
    assert "mcap_write" in bench_burst.format_burst_table(out)
