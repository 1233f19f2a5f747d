"""The LF controller (notes §5) in closed loop with the nonlinear slipping plant."""

import numpy as np
import pytest

from tubempc.controllers.base import Command, Controller, Observation
from tubempc.controllers.lf import LinearFeedbackController
from tubempc.robot import measure, plant_step, tracking_error
from tubempc.robot.model import RobotParams
from tubempc.scenario import build_reference, build_slip, load_scenario


def _closed_loop(name, pose0=None, slip_noise=None, pose_noise=True, seed=0):
    """Run LF on the scenario; return the errors (T-1, 3) after each step and the commands."""
    sc = load_scenario(name)
    ref = build_reference(sc)
    slip = build_slip(sc, len(ref))
    r = sc.robot
    ctrl = LinearFeedbackController(r, sc.lf.beta, sc.lf.xi)
    rng = np.random.default_rng(seed)
    noise = sc.slip.measurement_noise_std if slip_noise is None else slip_noise
    pose = np.array(sc.initial_pose if pose0 is None else pose0, dtype=float)
    errors, commands = [], []
    for k in range(len(ref) - 1):
        measured = pose + (rng.normal(0.0, sc.noise.state_std) if pose_noise else 0.0)
        obs = Observation(
            k, float(ref.t[k]), measured, measure(slip.at(k), rng, noise), ref.window(k, 0)
        )
        cmd = ctrl.step(obs)
        commands.append(cmd)
        pose = plant_step(pose, cmd.V, slip.at(k), r.Ts, r.b, r.substeps, vmax=r.v_track_max)
        errors.append(tracking_error(pose, ref.pose[k + 1]))
    return np.array(errors), commands


def test_protocol_and_command():
    ctrl = LinearFeedbackController(RobotParams())
    assert isinstance(ctrl, Controller)
    assert ctrl.name == "lf" and ctrl.horizon == 0
    sc = load_scenario("smoke")
    ref = build_reference(sc)
    obs = Observation(0, 0.0, np.array([0.0, 0.0, 0.0]), np.array([0.1, 0.1]), ref.window(0, 0))
    cmd = ctrl.step(obs)
    assert isinstance(cmd, Command) and cmd.status == "ok" and cmd.k == 0
    # zero error: u = 0 and the set-points are the slip-compensated reference
    np.testing.assert_allclose(cmd.u, 0.0, atol=1e-15)
    np.testing.assert_allclose(cmd.V, [ref.v_r[0] / 0.9, ref.v_l[0] / 0.9])
    ctrl.reset()


@pytest.mark.parametrize("v_ref, w_ref", [(1.0, 0.0), (0.5, 2.0), (0.1, -2.6), (1.4, 0.3)])
def test_linearised_closed_loop_poles(v_ref, w_ref):
    """ė = (J_e + J_u K) e has poles -2ξa and s² + 2ξa s + a² (a² = ω² + β v²)."""
    beta, xi = 1.0, 0.6
    ctrl = LinearFeedbackController(RobotParams(), beta, xi)
    k1, k2, k3 = ctrl.gains(v_ref, w_ref)
    M = np.array([[-k1, w_ref, 0.0], [-w_ref, 0.0, v_ref], [0.0, -k2 * np.sign(v_ref), -k3]])
    a = np.sqrt(w_ref**2 + beta * v_ref**2)
    expected = np.concatenate([[-2 * xi * a], np.roots([1.0, 2 * xi * a, a**2])])
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(M)), np.sort_complex(expected), atol=1e-9
    )
    assert np.all(np.linalg.eigvals(M).real < 0)


def test_exact_slip_knowledge_tracks_exactly():
    e, _ = _closed_loop("challenging", slip_noise=0.0, pose_noise=False)
    assert np.abs(e).max() < 1e-6  # only the plant's RK4 error remains


def test_challenging_closed_loop_small_errors():
    """Measured (seed 0): max |e_x| 7.8 mm, |e_y| 14.7 mm, |e_θ| 1.08°.

    The paper's LF on its own trajectory: 7 cm, 10 cm, 3.2° (order of magnitude only).
    """
    e, cmds = _closed_loop("challenging")
    emax = np.abs(e).max(axis=0)
    assert emax[0] < 0.03 and emax[1] < 0.05 and np.rad2deg(emax[2]) < 3.5
    V = np.array([c.V for c in cmds])
    assert np.abs(V).max() <= 2.0  # the slip-compensated set-points stay within the track bound


def test_agriculture_closed_loop_small_errors():
    """Measured (seed 0): max |e_x| 5.3 mm, |e_y| 17 mm, |e_θ| 1.44°.

    The paper's LF on its own trajectory: 9 cm, 7 cm, 2.6° (order of magnitude only).
    """
    e, _ = _closed_loop("agriculture")
    emax = np.abs(e).max(axis=0)
    assert emax[0] < 0.03 and emax[1] < 0.05 and np.rad2deg(emax[2]) < 3.5


def test_converges_from_an_initial_offset():
    e, _ = _closed_loop("challenging", pose0=(0.3, -0.2, 0.1))
    assert np.linalg.norm(e[0]) > 0.2
    assert np.abs(e[-100:]).max(axis=0)[:2].max() < 0.03  # back to the noise floor
    assert np.rad2deg(np.abs(e[-100:, 2]).max()) < 2.0


@pytest.mark.parametrize("beta, xi", [(0.0, 0.6), (1.0, -1.0), (float("nan"), 0.6)])
def test_bad_gains(beta, xi):
    with pytest.raises(ValueError):
        LinearFeedbackController(RobotParams(), beta, xi)
