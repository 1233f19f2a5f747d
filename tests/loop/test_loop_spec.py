"""The run's spec (tubempc.loop.spec) and the loop's rules for any system, in one process:
no router, no processes. Oracles: the in-process SystemController, simulate_system, and the
system file itself."""

from __future__ import annotations

import numpy as np
import pytest

from tubempc import kinds
from tubempc.artefact import cached_design
from tubempc.controllers.fleet import FleetStepper
from tubempc.controllers.system import SystemController, SystemObservation
from tubempc.errors import MessageError, SystemFileError
from tubempc.kinds import as_spec
from tubempc.kinds import from_description as spec_from_description
from tubempc.kinds.robot import RobotSpec
from tubempc.kinds.system import SystemSpec
from tubempc.loop import ControllerSession, ControllerStats
from tubempc.loop.plant import CommandInbox, CommandPolicy
from tubempc.scenario import build_reference, load_scenario
from tubempc.systems import load_system, simulate_system
from tubempc.systems.portable import from_portable, to_portable
from tubempc.wire import keys
from tubempc.wire import messages as m


@pytest.fixture(scope="module")
def lpv2():
    spec = SystemSpec(load_system("lpv2"), steps=30, seed=5)
    design, _ = cached_design(spec.design_problem())
    return spec, design


def _state(spec, k, x, seq=None, **kw):
    S = spec.system
    msg = m.SystemState(robot="a0", seq=k if seq is None else seq, stamp_ns=100 + k, k=k,
                        t=k * S.Ts, x=np.asarray(x, float), theta=S.schedule.at(k),
                        **kw)  # fmt: skip
    return keys.state("a0"), m.encode(msg)


def test_session_answers_a_system_as_its_controller_does(lpv2):
    """States of the real plant fed to the session give the inputs of the in-process run."""
    spec, design = lpv2
    sim = simulate_system(spec.system, design=design, seed=spec.seed)
    sess = ControllerSession(spec, lambda: spec.make_controller("online", design),
                             ControllerStats(design_hash=design.content_hash))  # fmt: skip
    for k in range(spec.steps):
        newest: dict = {}
        sess.take(*_state(spec, k, sim.x[k]), newest)
        batch = sess.plan(newest)  # the service's one path: a batch of one
        [(_, cmd)], [(_, diag)], errors = sess.answer(batch, batch.step(FleetStepper()), 7)
        assert not errors
        assert isinstance(cmd, m.SystemCommand) and cmd.k == k and cmd.seq == k
        assert np.array_equal(cmd.u, sim.u[k])  # bit for bit
        assert diag.nominal_state.shape == (spec.system.n,)
    assert sess.stats.invalid_states == 0


@pytest.mark.parametrize(
    "over, field",
    [
        ({"x": [1.0, 2.0, 3.0]}, "x"),  # lpv2 has 2 states
        ({"theta": [0.1, 0.2]}, "theta"),  # and 1 parameter
        ({"theta_preview": [0.1, 0.2]}, "theta_preview"),  # N x p or nothing
        ({"ref_k": 10**6}, "ref_k"),
    ],
)
def test_session_refuses_states_that_do_not_fit_the_system(lpv2, over, field):
    spec, design = lpv2
    sess = ControllerSession(spec, lambda: spec.make_controller("online", design),
                             ControllerStats())  # fmt: skip
    S = spec.system
    kw = dict(robot="a0", seq=0, stamp_ns=1, k=0, t=0.0, x=np.zeros(S.n), theta=S.schedule.at(0))
    kw.update(over)
    newest: dict = {}
    sess.take(keys.state("a0"), m.encode(m.SystemState(**kw)), newest)
    assert newest == {} and sess.stats.invalid_states == 1
    assert f"{field}:" in sess.last_error or field in sess.last_error


def test_a_plant_s_own_preview_is_used(lpv2):
    """theta_preview given by the plant replaces the system's prediction."""
    spec, design = lpv2
    ctrl = SystemController(spec.system, design)
    S, N = spec.system, ctrl.horizon
    held = np.full((N, S.p), S.schedule.at(0)[0])
    dx, A_seq, _, _ = ctrl.step_data(SystemObservation(k=0, x=S.x0, theta=S.schedule.at(0),
                                                       preview=held.ravel()))  # fmt: skip
    np.testing.assert_array_equal(A_seq, S.A(held))


def test_robot_state_on_a_system_run_is_refused(lpv2):
    spec, design = lpv2
    sess = ControllerSession(spec, lambda: spec.make_controller("online", design),
                             ControllerStats())  # fmt: skip
    robot_state = m.State(robot="a0", seq=0, stamp_ns=1, k=0, t=0.0, pose=np.zeros(3),
                          slip_measured=np.zeros(2), V_applied=np.zeros(2),
                          status="ok")  # fmt: skip
    sess.take(keys.state("a0"), m.encode(robot_state), {})
    assert sess.stats.invalid_states == 1 and "_t" in sess.last_error


def test_plant_inbox_and_policy_for_a_system(lpv2):
    spec, _ = lpv2
    inbox = CommandInbox(["a0"], run="n1", command_type=m.SystemCommand)
    robot_cmd = m.Command(robot="a0", seq=0, stamp_ns=0, k=0, V=[0.1, 0.1], u=[0, 0],
                          e=[0, 0, 0], status="ok", step_time_ms=0.1, design_hash="h",
                          run="n1")  # fmt: skip
    inbox.put(keys.cmd("a0"), m.encode(robot_cmd))
    assert inbox.invalid == 1
    good = m.SystemCommand(robot="a0", seq=0, stamp_ns=0, k=0, u=[0.25], status="ok",
                           step_time_ms=0.1, design_hash="h", run="n1")  # fmt: skip
    inbox.put(keys.cmd("a0"), m.encode(good))
    cmd = inbox.take("a0", 0)
    assert cmd == good
    plant = spec.make_plant(0)
    policy = CommandPolicy(["a0"], "realtime", watchdog_periods=2)
    d = policy.decide("a0", cmd, spec.held_input(plant), spec.safe_input(plant, 0))
    assert d.action == "apply" and d.V.tolist() == [0.25]
    plant.apply(d.V)
    d = policy.decide("a0", None, spec.held_input(plant), spec.safe_input(plant, 1))
    assert d.action == "hold" and d.V.tolist() == [0.25]
    d = policy.decide("a0", None, spec.held_input(plant), spec.safe_input(plant, 1))
    assert d.action == "stop" and np.array_equal(d.V, spec.system.reference(1)[1])


def test_system_plant_draws_simulate_s_disturbances(lpv2):
    spec, design = lpv2
    sim = simulate_system(spec.system, design=design, seed=spec.seed)
    plant = spec.make_plant(0)
    for k in range(spec.steps):
        np.testing.assert_array_equal(plant.x, sim.x[k])
        plant.apply(sim.u[k])
    other = spec.make_plant(1)  # another agent: its own stream
    other.apply(sim.u[0])
    assert not np.array_equal(other.x, sim.x[1])


def test_portable_system_is_the_same_system():
    for name in ("lpv2", "vehicle"):
        S = load_system(name).for_run(50)
        back = from_portable(to_portable(S))
        assert back.design_problem().problem_hash() == S.design_problem().problem_hash()
        np.testing.assert_array_equal(back.schedule.values, S.schedule.values)
        assert (back.steps, back.horizon, back.preview) == (S.steps, S.horizon, S.preview)
        spec = spec_from_description(SystemSpec(S, seed=4).describe())
        assert spec.kind == "system" and spec.seed == 4 and spec.steps == 50
        assert back.labels("states") == S.labels("states")  # names and units travel too
        assert back.labels("parameters") == S.labels("parameters")


def test_a_system_s_names_and_units_come_from_its_file(tmp_path):
    V = load_system("vehicle")
    assert V.labels("states") == ("e_y [m]", "de_y [m/s]", "e_psi [rad]", "de_psi [rad/s]")
    assert V.labels("inputs") == ("delta [rad]", "M_z [kN m]")
    assert V.labels("parameters") == ("inv_speed [s/m]",) and V.names("states")[0] == "e_y"
    L = load_system("lpv2")  # none given: the defaults
    assert L.labels("states") == ("x1", "x2") and L.labels("inputs") == ("u1",)
    doc = to_portable(L)
    doc.pop("labels")  # a portable system written before names travelled
    assert from_portable(doc).labels("states") == ("x1", "x2")
    doc = to_portable(V)
    doc["labels"]["state_names"] = ["a", "b"]  # not one per state
    with pytest.raises(SystemFileError, match="4 entries") as e:
        from_portable(doc)
    assert e.value.field == "labels.state_names"
    from importlib import resources

    text = (resources.files("tubempc") / "systems" / "lpv2.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("Ts = 0.1", 'Ts = 0.1\nstates = ["only one"]'))
    with pytest.raises(SystemFileError) as e:
        load_system(str(bad))
    assert e.value.field == "system.states"


@pytest.mark.parametrize(
    "damage, field",
    [
        (lambda d: d.pop("B"), "B"),
        (lambda d: d.update(portable=99), "portable"),
        (lambda d: d.update(A_terms=[[["x"]]]), "A_terms"),
        (lambda d: d.update(X={"A": [[1.0]]}), "b"),
        (lambda d: d.update(schedule=[[float("nan")]]), "schedule"),
        (lambda d: d.update(preview="psychic"), "preview"),
    ],
)
def test_malformed_portable_system_names_the_field(damage, field):
    d = to_portable(load_system("lpv2"))
    damage(d)
    with pytest.raises(SystemFileError) as ei:
        from_portable(d)
    assert ei.value.field == field


def test_a_robot_run_announces_its_csv_trajectory(tmp_path):
    """The announcement of a scenario whose reference is a CSV file carries the file's
    content: read on another machine (here: the file deleted), the same reference."""
    csv = tmp_path / "wp.csv"
    csv.write_text("x,y\n0,0\n5,0\n5,5\n")
    (tmp_path / "s.toml").write_text('[trajectory]\nkind = "csv"\ncsv = "wp.csv"\n')
    spec = RobotSpec(load_scenario(tmp_path / "s.toml"))
    described = spec.describe()
    assert described["trajectory"]["csv_text"] == csv.read_text()
    want = build_reference(spec.scenario)
    csv.unlink()
    again = spec_from_description(m.RunInfo(seq=0, stamp_ns=0, scenario=described,
                                            robots=("r0",), clock="lockstep").scenario)  # fmt: skip
    got = build_reference(again.scenario)
    np.testing.assert_array_equal(got.pose, want.pose)
    assert again.design_problem().problem_hash() == spec.design_problem().problem_hash()


def test_per_agent_keys_carry_the_robot_s_or_a_system_s_messages():
    # the shipped kinds' first (a kind registered since, e.g. tests/test_toy_kind.py, after)
    assert keys.message_types_for_key("tubempc/a0/state")[:2] == (m.State, m.SystemState)
    assert keys.message_types_for_key("tubempc/a0/cmd")[:2] == (m.Command, m.SystemCommand)
    assert keys.message_types_for_key("tubempc/a0/diag")[:1] == (m.Diagnostics,)
    assert keys.message_types_for_key("tubempc/run/info") == (m.RunInfo,)
    assert keys.message_types_for_key("tubempc/alive/plant") == ()
    with pytest.raises(MessageError):
        keys.message_types_for_key("elsewhere/a0/state")


def test_as_spec_takes_scenarios_systems_and_specs():
    assert as_spec(load_scenario("smoke")).kind == "robot"
    sspec = as_spec(load_system("lpv2"))
    assert sspec.kind == "system" and as_spec(sspec) is sspec
    with pytest.raises(TypeError):
        as_spec("lpv2")
    with pytest.raises(ValueError, match="online or offline or lf or nominal, not 'mpc'"):
        sspec.make_controller("mpc", None)
    with pytest.raises(ValueError, match="design artefact"):
        sspec.make_controller("lf", None)


@pytest.mark.parametrize(
    "old, new",
    [("RobotSpec", RobotSpec), ("SystemSpec", SystemSpec), ("as_spec", as_spec),
     ("spec_from_description", spec_from_description)],
)
def test_the_names_that_moved_to_kinds_still_work_with_a_warning(old, new):
    import tubempc.loop.spec as old_home

    with pytest.warns(DeprecationWarning, match="moved to tubempc.kinds"):
        assert getattr(old_home, old) is new


def test_the_registry_names_the_shipped_kinds():
    assert {"robot", "system"} <= set(kinds.names())
    assert kinds.named("robot") is RobotSpec and kinds.named("system") is SystemSpec
    with pytest.raises(KeyError, match="unknown kind"):
        kinds.named("no-such-kind")
    with pytest.raises(TypeError):
        kinds.register(object)


def test_the_options_choose_the_kind_and_are_passed_on():
    """`--system` chooses the system's kind, `--scenario` (given) the robot's, neither the
    fallback (the robot's default scenario); two at once, or one with `--run`, are refused;
    what each kind passes on to the services builds the same run again."""
    from types import SimpleNamespace as NS

    from tubempc import kinds
    from tubempc.errors import TubeMPCError

    base = dict(run=None, system=None, scenario="smoke", scenario_given=False, steps=None,
                seed=None, horizon=None)  # fmt: skip
    robot = kinds.from_options(NS(**base))
    assert robot.kind == "robot" and robot.name == "smoke"
    system = kinds.from_options(NS(**dict(base, system="lpv2", steps=12, seed=3)))
    assert (system.kind, system.steps, system.seed) == ("system", 12, 3)
    args = kinds.option_args(NS(**dict(base, system="lpv2", steps=12, seed=3)))
    assert args == ["--system", "lpv2", "--steps", "12", "--seed", "3"]
    assert kinds.option_args(NS(**dict(base, horizon=4))) == ["--scenario", "smoke",
                                                               "--horizon", "4"]  # fmt: skip
    with pytest.raises(TubeMPCError, match="give either --system or --scenario, not both"):
        kinds.from_options(NS(**dict(base, system="lpv2", scenario_given=True)))
    with pytest.raises(TubeMPCError, match="give one of --run"):
        kinds.from_options(NS(**dict(base, run="x.json", system="lpv2")))
    with pytest.raises(TubeMPCError, match="--steps is an option of --system"):
        kinds.from_options(NS(**dict(base, steps=5)))
    with pytest.raises(TubeMPCError, match="--seed must be >= 0"):
        kinds.from_options(NS(**dict(base, system="lpv2", seed=-1)))
