"""Many robots stepped at once: the batch paths against the single-robot ones (the oracle).

Every batched quantity — tubes and offsets (23)-(27), (31), the QP (28)-(31), the control law
(5) with its fallbacks, the robot's commands — must equal what the per-robot code computes for
the same inputs (to the QP tolerance), including the robots that fail.
"""

import numpy as np
import pytest

from tubempc.controllers import make_controller
from tubempc.controllers.base import Observation
from tubempc.controllers.fleet import FleetStepper
from tubempc.controllers.robot import (
    OnlineTubeController,
    RobotInputs,
    step_online_batch,
    tube_config,
)
from tubempc.errors import DimensionError
from tubempc.mpc import BatchNominalMPC, NominalMPC
from tubempc.robot.design import design_for
from tubempc.robot.error import A_matrix
from tubempc.scenario import build_reference, load_scenario
from tubempc.sets import Polytope
from tubempc.tube import TubeW, batch_offsets, gain_operator, reachable_tube, tightened_offsets
from tubempc.tube_mpc import BatchTubeMPC, OnlineTubeMPC


@pytest.fixture(scope="module")
def robot():
    sc = load_scenario("challenging")
    art = design_for(sc)[0]
    return sc, art


def _inputs(robot, rng, M, N=3):
    """Per-robot (x, A_seq, hu_seq) of the challenging robot at random points of Γ."""
    sc, art = robot
    helper = OnlineTubeController(sc, art, N)
    vr = rng.uniform(0.1, 1.4, (M, N))
    vl = rng.uniform(0.1, 1.4, (M, N))
    slip = rng.uniform(0.0, 0.1, (M, 2))
    A = np.stack([A_matrix(vr[j], vl[j], slip[j], sc.robot.Ts, sc.robot.b) for j in range(M)])
    hu = np.stack([helper.input_offsets(vr[j], vl[j], slip[j]) for j in range(M)])
    x = rng.uniform(-1, 1, (M, 3)) * np.array([0.05, 0.05, 0.05])
    return x, A, hu


@pytest.mark.parametrize("centred", [True, False])
def test_batch_offsets_equal_the_single_tube(robot, rng, centred):
    sc, art = robot
    cfg = tube_config(sc, art, 6)
    W = (
        cfg.W
        if centred
        else TubeW(center=np.array([1e-3, -2e-3, 1e-3]), generators=cfg.W.generators)
    )
    L = gain_operator(cfg.B, cfg.P, cfg.R)
    _, A, hu = _inputs(robot, rng, 9, 6)
    K, A_cl, hx_b, hu_b, hf_b = batch_offsets(
        A, cfg.B, L, W, cfg.H_x, cfg.h_x, cfg.H_u, hu, cfg.H_f, cfg.h_f
    )
    for j in range(9):
        tube = reachable_tube(A[j], cfg.B, L, W)
        hx, huj, hf = tightened_offsets(tube, cfg.H_x, cfg.h_x, cfg.H_u, hu[j], cfg.H_f, cfg.h_f)
        np.testing.assert_allclose(K[j], tube.K, rtol=0, atol=1e-14)
        np.testing.assert_allclose(A_cl[j], tube.A_cl, rtol=0, atol=1e-14)
        np.testing.assert_allclose(hx_b[j], hx, rtol=0, atol=1e-13)
        np.testing.assert_allclose(hu_b[j], huj, rtol=0, atol=1e-13)
        np.testing.assert_allclose(hf_b[j], hf, rtol=0, atol=1e-13)


def test_batch_offsets_vertex_form(robot, rng):
    sc, art = robot
    cfg = tube_config(sc, art, 4)
    tri = Polytope.from_vertices(
        np.array([[0.003, 0, 0], [-0.003, 0.002, 0.001], [0, -0.003, -0.004], [0, 0, 0.004]])
    )
    W = TubeW.from_polytope(tri)
    assert not W.is_zonotope
    L = gain_operator(cfg.B, cfg.P, cfg.R)
    _, A, hu = _inputs(robot, rng, 3, 4)
    _, _, hx_b, hu_b, hf_b = batch_offsets(
        A, cfg.B, L, W, cfg.H_x, cfg.h_x, cfg.H_u, hu, cfg.H_f, cfg.h_f
    )
    for j in range(3):
        hx, huj, hf = tightened_offsets(
            reachable_tube(A[j], cfg.B, L, W), cfg.H_x, cfg.h_x, cfg.H_u, hu[j], cfg.H_f, cfg.h_f
        )
        np.testing.assert_allclose(hx_b[j], hx, atol=1e-13)
        np.testing.assert_allclose(hu_b[j], huj, atol=1e-13)
        np.testing.assert_allclose(hf_b[j], hf, atol=1e-13)


def _qp_data(robot, rng, M, N=3):
    sc, art = robot
    cfg = tube_config(sc, art, N)
    L = gain_operator(cfg.B, cfg.P, cfg.R)
    x, A, hu = _inputs(robot, rng, M, N)
    _, _, hx, hu_t, hf = batch_offsets(
        A, cfg.B, L, cfg.W, cfg.H_x, cfg.h_x, cfg.H_u, hu, cfg.H_f, cfg.h_f
    )
    single = NominalMPC(cfg.B, cfg.Phi, cfg.Lambda, cfg.P_f, cfg.H_x, cfg.H_u, cfg.H_f, N)
    return cfg, single, x, A, hx, hu_t, hf


def test_block_diagonal_qp_equals_each_qp(robot, rng):
    cfg, single, x, A, hx, hu, hf = _qp_data(robot, rng, 11)
    stack = BatchNominalMPC(single, 16)  # 5 unused blocks: dummies
    hx[3, 2] = -np.inf  # an empty tightened set: decided without a solve
    hu[5, 1, 0] = np.nan  # a NaN offset
    for _ in range(2):  # set up, then updated in place
        sols = stack.solve(x, A, hx, hu, hf)
        for j, sol in enumerate(sols):
            ref = single.solve(x[j], A[j], hx[j], hu[j], hf[j])
            assert sol is not None and sol.status == ref.status
            if ref.ok:
                np.testing.assert_allclose(sol.g, ref.g, atol=1e-7)
                np.testing.assert_allclose(sol.x, ref.x, atol=1e-7)
                assert sol.objective == pytest.approx(ref.objective, rel=1e-6, abs=1e-9)
        assert [s.status for s in sols].count("solved") == 9
        x = x + 0.01


def test_an_infeasible_block_is_left_to_the_single_solver(robot, rng):
    cfg, single, x, A, hx, hu, hf = _qp_data(robot, rng, 4)
    x[2] = [0.499, 0.0, 0.0]  # x̃_1 = A x̃_0 + B g cannot reach the tightened box from here
    hx[2, 1:, 0] = 0.0
    stack = BatchNominalMPC(single, 4)
    sols = stack.solve(x, A, hx, hu, hf)
    assert single.solve(x[2], A[2], hx[2], hu[2], hf[2]).status == "infeasible"
    assert all(s is None for s in sols)  # nothing guessed for the others either
    # the stack recovers at the next call
    hx[2, 1:, 0] = 0.5
    x[2] = 0.0
    assert all(s is not None and s.ok for s in stack.solve(x, A, hx, hu, hf))


@pytest.mark.parametrize("nominal", ["measured", "propagate"])
def test_batch_controller_equals_single_controllers_in_closed_loop(robot, rng, nominal):
    sc, art = robot
    cfg = tube_config(sc, art, nominal=nominal)
    M = 24
    singles = [OnlineTubeMPC(cfg) for _ in range(M)]
    batched = [OnlineTubeMPC(cfg) for _ in range(M)]
    batch = BatchTubeMPC(cfg)
    statuses = set()
    for k in range(25):
        x, A, hu = _inputs(robot, rng, M)
        if k == 4:
            x[3] = np.nan  # non-finite measurement: the safe stop
        if k == 9:
            x[5] = [0.49, 0.49, 0.3]  # infeasible QP: fallbacks
        r1 = [s.step(x[j], A[j], hu[j]) for j, s in enumerate(singles)]
        r2 = batch.step(batched, x, A, hu[:, :, :])
        for a, b in zip(r1, r2):
            statuses.add(b.status)
            assert a.status == b.status and a.qp.status == b.qp.status
            np.testing.assert_allclose(b.u, a.u, atol=1e-7)
            np.testing.assert_allclose(b.x_nominal, a.x_nominal, atol=1e-7)
            assert a.counters == b.counters
    assert "ok" in statuses and len(statuses) > 1  # fallbacks were exercised


def test_batch_refuses_foreign_controllers_and_bad_shapes(robot, rng):
    sc, art = robot
    batch = BatchTubeMPC(tube_config(sc, art))
    other = OnlineTubeMPC(tube_config(sc, art, 5))
    x, A, hu = _inputs(robot, rng, 1)
    with pytest.raises(ValueError):
        batch.step([other], x, A, hu)
    with pytest.raises(DimensionError):
        batch.step([OnlineTubeMPC(tube_config(sc, art))], x[:, :2], A, hu)


def _observations(sc, rng, M, N):
    ref = build_reference(sc)
    out = []
    for _ in range(M):
        k = int(rng.integers(0, 150))
        w = ref.window(k, N)
        pose = w.pose[0] + rng.normal(0, [0.02, 0.02, 0.02])
        out.append(Observation(k, k * sc.robot.Ts, pose, rng.uniform(0.1, 0.2, 2), w))
    return out


def test_robot_batch_commands_equal_single_commands(robot, rng):
    sc, art = robot
    M = 12
    a = [OnlineTubeController(sc, art) for _ in range(M)]
    b = [OnlineTubeController(sc, art) for _ in range(M)]
    batch = BatchTubeMPC(a[0].core.cfg)
    for _ in range(5):
        obs = _observations(sc, rng, M, 3)
        c1 = [c.step(o) for c, o in zip(a, obs)]
        cols = step_online_batch(batch, b, RobotInputs.of(obs))
        c2: list = [None] * M
        for p, j in enumerate(cols.index):
            c2[j] = cols.answer(p)
        c2 = [cols.results.get(j, c) for j, c in enumerate(c2)]
        assert len(cols.index) > 0
        for x, y in zip(c1, c2):
            assert x.k == y.k and x.status == y.status
            np.testing.assert_allclose(y.V, x.V, atol=1e-7)
            np.testing.assert_allclose(y.e, x.e, atol=1e-15)
            for key in ("tightened_x_b", "tightened_u_b", "tube_support", "tightened_f_b"):
                np.testing.assert_allclose(getattr(y.diag, key), getattr(x.diag, key),
                                           atol=1e-12)
            assert y.diag.qp_status == x.diag.qp_status
            np.testing.assert_allclose(y.diag.nominal_plan, np.ravel(x.diag.nominal_plan),
                                       atol=1e-7)  # fmt: skip


def test_fleet_stepper_mixes_controllers_and_isolates_failures(robot, rng):
    sc, art = robot
    kinds = ["online"] * 6 + ["lf", "offline"]
    ctrls = [make_controller(k, sc, art) for k in kinds]
    twins = [make_controller(k, sc, art) for k in kinds]
    stepper = FleetStepper(min_batch=4)
    obs = _observations(sc, rng, len(ctrls), 3)
    out = stepper.step(ctrls, obs).as_list()
    ref = [c.step(o) for c, o in zip(twins, obs)]
    assert stepper.batches == 1 and stepper.batched == 6 and stepper.single == 2
    for x, y in zip(ref, out):
        np.testing.assert_allclose(y.V, x.V, atol=1e-7)
    # a malformed window breaks the batch before any state changed: robot by robot instead,
    # and only the robot with the bad window fails
    bad = list(_observations(sc, rng, len(ctrls), 3))
    w = bad[1].ref
    bad[1] = Observation(
        bad[1].k,
        bad[1].t,
        bad[1].pose,
        bad[1].slip_measured,
        type(w)(w.pose[:2], w.v_r[:2], w.v_l[:2]),
    )
    out = stepper.step(ctrls, bad).as_list()
    assert stepper.batch_errors == 1
    assert isinstance(out[1], Exception)
    assert all(not isinstance(r, Exception) for j, r in enumerate(out) if j != 1)


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_large_and_varying_batches_use_a_bounded_set_of_stacks(robot, rng):
    sc, art = robot
    cfg = tube_config(sc, art)
    batch = BatchTubeMPC(cfg)
    M = 150  # three stacks: 64 + 64 + 22 (rounded to 24)
    singles = [OnlineTubeMPC(cfg) for _ in range(M)]
    batched = [OnlineTubeMPC(cfg) for _ in range(M)]
    x, A, hu = _inputs(robot, rng, M)
    for a, b in zip([s.step(x[j], A[j], hu[j]) for j, s in enumerate(singles)],
                    batch.step(batched, x, A, hu)):  # fmt: skip
        assert a.status == b.status
        np.testing.assert_allclose(b.u, a.u, atol=1e-7)
    alone = OnlineTubeMPC(cfg)
    solved, big = 0, 0.0
    for size in rng.integers(1, M, 25):  # a loaded controller drains queues of any length
        x, A, hu = _inputs(robot, rng, int(size))
        x *= 8.0  # errors up to 0.4 m: inputs well away from zero
        for j, r in enumerate(batch.step(batched[:size], x, A, hu)):
            alone.reset()
            a = alone.step(x[j], A[j], hu[j])
            assert (r.status == "ok") == (a.status == "ok")  # (fallbacks depend on the past)
            if a.status == "ok":
                # (large errors: a badly conditioned QP, whose minimiser moves by up to ~1e-5
                # between two stops at PIQP's 1e-9 tolerance with different scalings)
                np.testing.assert_allclose(r.u, a.u, atol=2e-5)
                solved += 1
                big = max(big, float(np.abs(a.u).max()))
    assert solved > 100 and big > 0.1
    assert len(batch._stacks) <= BatchTubeMPC.STACK_MAX // BatchTubeMPC.STACK_STEP


def test_a_prepared_fleet_sets_up_nothing_while_it_serves(robot, rng):
    """FleetStepper.prepare sets up every stack bursts of the fleet can use (split in any two
    parts): serving then creates no stack and no PIQP solver (memory stays flat), and the
    commands are still the single path's."""
    sc, art = robot
    M = 70  # stacks 4 .. 64
    ctrls = [make_controller("online", sc, art) for _ in range(M)]
    twins = [make_controller("online", sc, art) for _ in range(M)]
    lf = [make_controller("lf", sc, art) for _ in range(5)]  # nothing to prepare for these
    stepper = FleetStepper(min_batch=4)
    stepper.prepare(ctrls + lf)
    (batch,) = stepper._batchers.values()
    solvers = {cap: st._solver for cap, st in batch._stacks.items()}
    assert sorted(solvers) == list(range(4, 65, 4)) and all(solvers.values())
    for _ in range(6):
        cut = int(rng.integers(4, M - 4))
        for part, ref in ((ctrls[:cut], twins[:cut]), (ctrls[cut:], twins[cut:])):
            obs = _observations(sc, rng, len(part), 3)
            for x, y in zip([c.step(o) for c, o in zip(ref, obs)],
                            stepper.step(part, obs).as_list()):  # fmt: skip
                assert x.status == y.status
                np.testing.assert_allclose(y.V, x.V, atol=1e-7)
    assert stepper.batches == 12
    assert {cap: st._solver for cap, st in batch._stacks.items()} == solvers  # same objects
    small = FleetStepper(min_batch=4)
    small.prepare(ctrls[:9])  # a fleet of 9: stacks 4, 8, 12 only
    assert sorted(next(iter(small._batchers.values()))._stacks) == [4, 8, 12]


def test_an_infeasible_robot_is_solved_alone_for_a_while(robot, rng):
    sc, art = robot
    cfg = tube_config(sc, art)
    batch = BatchTubeMPC(cfg)
    ctrls = [OnlineTubeMPC(cfg) for _ in range(8)]
    x, A, hu = _inputs(robot, rng, 8)
    x[3] = [0.49, 0.49, 0.3]  # infeasible: fails its stack once, then stays out of it
    res = batch.step(ctrls, x, A, hu)
    assert res[3].status != "ok" and all(r.status == "ok" for j, r in enumerate(res) if j != 3)
    assert ctrls[3]._batch_solo == BatchTubeMPC.SOLO_STEPS
    stack = batch._stacks[8]
    assert stack._solver is None  # the failed stack is set up afresh at its next solve
    batch.step(ctrls, x, A, hu)
    solver = stack._solver
    assert solver is not None
    batch.step(ctrls, x, A, hu)  # robot 3 still infeasible, but alone: the stack is kept
    assert stack._solver is solver and ctrls[3]._batch_solo == BatchTubeMPC.SOLO_STEPS
    x[3] = 0.0
    for _ in range(BatchTubeMPC.SOLO_STEPS):
        batch.step(ctrls, x, A, hu)
    assert ctrls[3]._batch_solo == 0  # back in the stack


@pytest.mark.network
@pytest.mark.parametrize(
    "known, prefix", [(True, None), (False, "r"), (True, "r")],
    ids=["robots", "prefix", "robots+prefix"],
)
def test_controller_service_steps_a_burst_as_one_batch(robot, tmp_path, rng, known, prefix):
    """The service end to end on 127.0.0.1: six robots' states published back to back are
    answered by one batch, with the commands the robots' own controllers compute alone. The
    stacks six robots can use (4 and 8 blocks) are set up once: at the start for a known fleet,
    when the robots appear for one found by prefix. With a prefix the states come through one
    subscription queued by Zenoh (``bus.subscribe_queued``), else one callback per robot."""
    import threading
    import time

    from services import bus
    from services import controller as controller_service
    from services.launcher import free_port
    from tubempc.artefact import save
    from tubempc.wire import keys
    from tubempc.wire import messages as m

    sc, art = robot
    art_path = tmp_path / "design.json"
    save(art, art_path)
    robots = [f"r{j}" for j in range(6)]
    port = free_port()
    stop, ready, result = threading.Event(), threading.Event(), {}

    def run():
        try:
            result["stats"] = controller_service.main(
                bus.make_config("peer", listen=[f"tcp/127.0.0.1:{port}"]),
                sc,
                robots=robots if known else None,
                fleet_prefix=prefix,
                artefact_cache=art_path,
                design_timeout_s=0.5,
                # a burst is what arrives within 50 ms of quiet (not 0.3: on a loaded machine
                # six puts back to back can be further apart, and then no batch forms)
                gather_s=0.05,
                gather_max_s=0.5,
                stop_event=stop,
                ready_event=ready,
            )
        except BaseException as e:  # noqa: BLE001 - reported below
            result["error"] = e

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(60), result
    ref = build_reference(sc)
    states = [
        m.State(robot=r, seq=0, stamp_ns=time.time_ns(), k=5 * j, t=0.35 * 5 * j,
                pose=ref.pose[5 * j] + rng.normal(0, 0.01, 3), slip_measured=[0.12, 0.15],
                V_applied=[0.0, 0.0], status="ok")
        for j, r in enumerate(robots)
    ]  # fmt: skip
    cmds: dict[str, m.Command] = {}
    conf = bus.make_config("peer", connect=[f"tcp/127.0.0.1:{port}"])
    try:
        with bus.open_session(conf) as session:
            sub = session.declare_subscriber(
                keys.all_cmds(), lambda s: cmds.setdefault(*_robot_cmd(s, m))
            )
            pubs = [bus.state_publisher(session, r) for r in robots]
            deadline = time.monotonic() + 20
            while not all(p.matching_status.matching for p in pubs):
                assert time.monotonic() < deadline, "no subscriber matched"
                time.sleep(0.01)
            for p, st in zip(pubs, states):  # one burst
                bus.put_message(p, st)
            deadline = time.monotonic() + 20
            while len(cmds) < len(robots) and time.monotonic() < deadline:
                time.sleep(0.01)
            sub.undeclare()
    finally:
        stop.set()
        thread.join(timeout=30)
    assert "error" not in result, result
    stats = result["stats"]
    assert set(cmds) == set(robots), sorted(cmds)
    assert stats.batches >= 1 and stats.batched_steps >= 4, stats
    assert stats.solver_setups == 2, stats
    for st in states:  # the oracle: each robot's own controller, alone
        alone = OnlineTubeController(sc, art)
        obs = Observation(st.k, st.t, st.pose, st.slip_measured, ref.window(st.k, alone.horizon))
        np.testing.assert_allclose(cmds[st.robot].V, alone.step(obs).V, atol=1e-7)


def _robot_cmd(sample, m):
    c = m.decode(bytes(sample.payload), m.Command)
    return c.robot, c


def test_a_block_that_was_a_dummy_keeps_no_stale_bound():
    """A double integrator whose optimum has |g| > 1, with box rows (bounds), paired rows
    (two-sided) and one-sided terminal rows: blocks turn from dummies into systems and back,
    and every solution stays the single solver's."""
    A1 = np.array([[1.0, 1.0], [0.0, 1.0]])
    B = np.array([[0.5], [1.0]])
    N = 4
    H_x = np.vstack([np.eye(2), -np.eye(2)])
    H_u = np.array([[1.0], [-1.0]])
    H_f = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 0.0]])
    single = NominalMPC(B, np.eye(2), 0.1 * np.eye(1), np.eye(2), H_x, H_u, H_f, N)
    stack = BatchNominalMPC(single, 4)
    A = np.broadcast_to(A1, (4, N, 2, 2)).copy()
    hx = np.full((4, N + 1, 4), 10.0)
    hu = np.full((4, N, 2), 5.0)
    hf = np.full((4, 3), 8.0)
    x0 = np.array([[4.0, -3.0], [-5.0, 2.0], [3.0, 3.0], [-2.0, -4.0]])
    for count in (3, 4, 2, 4, 1, 4):
        sols = stack.solve(x0[:count], A[:count], hx[:count], hu[:count], hf[:count])
        for j, sol in enumerate(sols):
            ref = single.solve(x0[j], A[j], hx[j], hu[j], hf[j])
            assert ref.ok and sol is not None and sol.ok
            assert np.abs(ref.g).max() > 1.0  # a stale ±1 bound would bind
            np.testing.assert_allclose(sol.g, ref.g, atol=1e-6)
        x0 = x0[[1, 2, 3, 0]]  # each block sees other systems next time
