"""tubempc.loop.lockstep: the plant's and the controller's rules in one process, the wire's
bytes between them — the loop of every in-process run (no network)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tubempc import kinds
from tubempc.controllers import make_controller
from tubempc.errors import TubeMPCError
from tubempc.loop.lockstep import Lockstep
from tubempc.scenario import load_scenario
from tubempc.sim import Plant, run_loop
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
