"""tubempc.loop.lockstep: the plant's and the controller's rules in one process, the wire's
bytes between them — the loop of every in-process run (no network)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from services.cli import main
from tubempc import kinds
from tubempc.analysis.load import load
from tubempc.controllers import make_controller
from tubempc.errors import TubeMPCError
from tubempc.kinds.robot.recording import robot_run
from tubempc.loop.lockstep import Lockstep, recorded
from tubempc.robot.design import design_for
from tubempc.scenario import load_scenario
from tubempc.sim import Plant, run_loop, simulate
from tubempc.studies import DisturbedPlant
from tubempc.systems import load_system, simulate_system
from tubempc.wire import messages as m


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("smoke")


def _lf(scenario):
    return make_controller("lf", scenario)


def test_every_step_is_the_wire_s_the_plant_records_what_it_applied(scenario):
    """Each state names the command the plant applied in the step before it (its digest)
    and carries the run's nonce; each command answers its state's step, of that run."""
    plant = Plant(scenario)
    loop = Lockstep(kinds.as_spec(plant), {"r0": plant}, {"r0": _lf(scenario)})
    steps = []
    while loop.running:
        steps.extend(loop.step())
    assert len(steps) == plant.steps == len(scenario_ref(scenario)) - 1
    run = loop.plant.run
    for before, step in zip(steps, steps[1:]):
        assert step.state.applied == m.command_digest(before.command)
        assert step.state.run == run == step.command.run
        assert step.command.k == step.k == step.state.k and step.decision.action == "apply"
    assert steps[-1].final is not None and steps[-1].final.status == "done"
    assert steps[-1].final.applied == m.command_digest(steps[-1].command)
    assert all(s.diagnostics is not None for s in steps)  # (built unless asked not to)


def scenario_ref(scenario):
    return kinds.as_spec(scenario).ref


class _NaNAt:
    """The LF controller, but a non-finite input at the steps in ``bad``."""

    def __init__(self, inner, bad):
        self.inner, self.bad = inner, set(bad)
        self.name, self.horizon = inner.name, inner.horizon

    def reset(self):
        self.inner.reset()

    def step(self, obs):
        cmd = self.inner.step(obs)
        return dataclasses.replace(cmd, V=np.full(2, np.nan)) if obs.k in self.bad else cmd


def test_a_command_the_wire_refuses_stops_the_robot_and_its_reference_waits(scenario):
    """A non-finite input is no command (the wire refuses it): the plant stops the robot (V =
    0), says so in its next state, and the reference waits for it — in process as over the
    bus; the run lasts one step longer and ends at the end of the reference."""
    plant = Plant(scenario)
    res = run_loop(plant, _NaNAt(_lf(scenario), bad={5}))
    steps = plant.steps
    assert len(res.t) == steps + 1  # one step paused
    assert np.array_equal(res.V_applied[5], np.zeros(2))
    assert np.isnan(res.V_req[5]).all() and res.status[5] == "ok"
    # the reference of step 6 is the one of step 5 (it waited), then on to the end
    assert np.array_equal(res.ref_pose[6], res.ref_pose[5])
    assert np.array_equal(res.ref_pose[-1], scenario_ref(scenario).pose[-1])


class _Raises(_NaNAt):
    def step(self, obs):
        if obs.k == 3:
            raise ZeroDivisionError("a controller's bug")
        return self.inner.step(obs)


def test_in_process_a_controller_s_failure_is_raised(scenario):
    with pytest.raises(ZeroDivisionError, match="a controller's bug"):
        run_loop(Plant(scenario), _Raises(_lf(scenario), ()))


def test_a_state_the_controller_refuses_is_raised_not_skipped(scenario):
    """A plant whose state is outside the run's bounds (here: a reference sample beyond the
    run's) is the caller's to see, with the session's reason."""
    plant = Plant(scenario)
    spec = kinds.as_spec(scenario)
    short = dataclasses.replace(scenario, trajectory=dataclasses.replace(
        scenario.trajectory, steps=5))  # fmt: skip
    loop = Lockstep(kinds.as_spec(short), {"r0": plant}, {"r0": _lf(scenario)},
                    steps=spec.steps)  # fmt: skip
    with pytest.raises(TubeMPCError, match="refused the state of r0"):
        while loop.running:
            loop.step()


# ----------------------------------------------------------------- an in-process run recorded
ON_THE_WIRE = ("t", "pose_measured", "e", "V_req", "V_applied", "u", "slip_measured", "v_ref",
               "distance_m", "status", "qp_status", "qp_iterations", "tightened_x_b",
               "tightened_u_b")


@pytest.mark.parametrize("controller", ["online", "lf"])
def test_a_recorded_in_process_run_reads_back_as_the_run(scenario, tmp_path, controller):
    """`simulate --record`: the messages of an in-process run, written as the recorder
    writes them, are the run — the analysis's run view equals the simulation's in every field
    the wire carries, its metrics are simulate's (but the step times), the record vouches
    for the whole run, and its commands name the design."""
    art = design_for(scenario)[0] if controller != "lf" else None
    path = tmp_path / "run.mcap"
    with recorded(path) as record:
        sim = simulate(scenario, controller, artefact=art, record=record)
    run = load(path)
    view = robot_run(run, "r0")
    for name in ON_THE_WIRE:
        a, b = getattr(view, name), getattr(sim, name)
        assert a.shape == b.shape and np.array_equal(a, b), name
    got, want = run.metrics(), sim.metrics(scenario)
    assert {k: got[k] for k in want if k != "step_time_ms"} == {
        k: v for k, v in want.items() if k != "step_time_ms"}
    assert run.coverage()["vouches"], run.coverage()
    hashes = {c.design_hash for c in run.robots["r0"].commands}
    assert hashes == {art.content_hash if art is not None else ""}


def test_a_recorded_system_run_reads_back_as_the_run(tmp_path):
    path = tmp_path / "run.mcap"
    with recorded(path) as record:
        sim = simulate_system(load_system("lpv2"), steps=40, seed=2, record=record)
    run = load(path)
    again = run.recorded_run("a0")
    for name in ("x", "u", "theta", "x_ref", "u_ref", "status", "qp_status", "tightening",
                 "x_nominal"):  # fmt: skip
        a, b = getattr(again, name), getattr(sim, name)
        assert a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), name
    got, want = run.metrics(), sim.metrics()
    assert {k: got[k] for k in want if k != "step_time_ms"} == {
        k: v for k, v in want.items() if k != "step_time_ms"}
    assert run.coverage()["vouches"], run.coverage()


@pytest.mark.parametrize("args, says", [
    (["--scenario", "smoke", "--record", "{existing}"], "File exists"),
    (["--system", "lpv2", "--runs", "2", "--record", "{new}"], "--record writes one run"),
])  # fmt: skip
def test_simulate_record_refuses_what_it_cannot_write(tmp_path, capsys, args, says):
    existing = tmp_path / "old.mcap"
    existing.write_bytes(b"an earlier recording")
    args = [a.format(existing=existing, new=tmp_path / "new.mcap") for a in args]
    assert main(["simulate", *args]) != 0
    assert says in capsys.readouterr().err
    assert existing.read_bytes() == b"an earlier recording"  # never overwritten
    assert not (tmp_path / "new.mcap").exists()


def test_a_plant_of_its_own_is_not_recorded_as_its_scenario(scenario, tmp_path):
    """A study's plant (its own slip, seed, disturbances) or another seed than its
    scenario's: a record would announce the scenario, which is not what ran — refused
    before a message is written."""
    for plant in (DisturbedPlant(scenario, 3, disturbance=True), Plant(scenario, seed=99)):
        path = tmp_path / f"{type(plant).__name__}.mcap"
        with pytest.raises(TubeMPCError, match="cannot be recorded"):
            with recorded(path) as record:
                run_loop(plant, _lf(scenario), record=record)
        assert load(path).report.complete and not load(path).robots  # finished, empty


@pytest.mark.parametrize("what", [["--scenario", "smoke"], ["--system", "lpv2", "--steps", "30"]])
def test_simulate_record_then_analyze_from_the_command_line(tmp_path, capsys, what):
    """The command line's way: `simulate --record` then `analyze --json` of the file gives
    the metrics `simulate --json` printed (but the step times)."""
    path = tmp_path / "run.mcap"
    assert main(["simulate", *what, "--record", str(path), "--json"]) == 0
    simulated = json.loads(capsys.readouterr().out)
    assert main(["analyze", str(path), "--json"]) == 0
    analysed = json.loads(capsys.readouterr().out)["metrics"]
    keys = [k for k in ("steps", "max_abs_error", "max_abs_state", "rms_error",
                        "constraint_violations", "infeasible_steps", "fallback_steps")
            if k in simulated]  # fmt: skip
    assert len(keys) >= 5 and simulated["steps"] > 0
    for key in keys:
        assert analysed[key] == simulated[key], key
