"""Plant kinematics with slip (tubempc.robot.model): exact cases and the RK4 order."""

import numpy as np
import pytest

from tubempc.errors import DimensionError
from tubempc.robot.model import (
    RobotParams,
    body_velocity,
    clip_tracks,
    kinematics,
    plant_step,
    unicycle_arc,
)

B = 0.5
TS = 0.35


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def test_robot_params_defaults_are_the_papers():
    p = RobotParams()
    assert (p.b, p.Ts, p.v_track_max, p.substeps) == (0.5, 0.35, 2.0, 10)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"b": 0.0}, "b"),
        ({"Ts": -1.0}, "Ts"),
        ({"v_track_max": float("nan")}, "v_track_max"),
        ({"substeps": 0}, "substeps"),
        ({"substeps": 2.5}, "substeps"),
    ],
)
def test_robot_params_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RobotParams(**kwargs)


def test_kinematics_formula():
    pose = np.array([1.0, 2.0, 0.3])
    V = np.array([1.2, 0.8])
    slip = np.array([0.1, 0.2])
    gr, gl = 0.9 * 1.2, 0.8 * 0.8
    v, w = (gr + gl) / 2, (gr - gl) / B
    np.testing.assert_allclose(
        kinematics(pose, V, slip, B), [v * np.cos(0.3), v * np.sin(0.3), w], rtol=1e-15
    )


def test_straight_line_exact():
    pose = plant_step([0.0, 0.0, 0.0], [1.0, 1.0], [0.0, 0.0], TS, B, 10)
    np.testing.assert_allclose(pose, [TS, 0.0, 0.0], atol=1e-15)
    # along a heading
    th = 0.7
    pose = plant_step([1.0, -1.0, th], [0.6, 0.6], [0.0, 0.0], TS, B, 3)
    np.testing.assert_allclose(pose, [1 + 0.6 * TS * np.cos(th), -1 + 0.6 * TS * np.sin(th), th])


def test_pure_rotation_exact():
    pose = plant_step([0.5, 0.5, 0.1], [1.0, -1.0], [0.0, 0.0], TS, B, 10)
    np.testing.assert_allclose(pose, [0.5, 0.5, 0.1 + 2.0 * TS / B], atol=1e-15)


def test_slip_halves_speed_exactly():
    pose = plant_step([0.0, 0.0, 0.0], [1.0, 1.0], [0.5, 0.5], TS, B, 10)
    np.testing.assert_allclose(pose, [0.5 * TS, 0.0, 0.0], atol=1e-15)
    v, w = body_velocity([1.0, 1.0], [0.5, 0.5], B)
    assert v == 0.5 and w == 0.0
    # on one track only: the robot turns towards the slipping side
    v, w = body_velocity([1.0, 1.0], [0.5, 0.0], B)
    assert v == 0.75 and w == pytest.approx(-1.0)


def test_rk4_fourth_order_against_exact_arc():
    pose0 = np.array([0.2, -0.1, 0.4])
    V, slip = np.array([1.4, 0.1]), np.array([0.16, 0.12])
    v, w = body_velocity(V, slip, B)
    exact = unicycle_arc(pose0, v, w, TS)
    errs = np.array(
        [np.linalg.norm(plant_step(pose0, V, slip, TS, B, n) - exact) for n in (1, 2, 4, 8)]
    )
    orders = np.log2(errs[:-1] / errs[1:])
    assert np.all(orders > 3.8) and np.all(orders < 4.2), orders
    assert np.linalg.norm(plant_step(pose0, V, slip, TS, B, 10) - exact) < 1e-7


def test_vectorised_matches_single(rng):
    M = 7
    pose = rng.normal(size=(M, 3))
    V = rng.uniform(-2, 2, size=(M, 2))
    slip = rng.uniform(0, 0.3, size=(M, 2))
    batch = plant_step(pose, V, slip, TS, B, 5)
    assert batch.shape == (M, 3)
    for j in range(M):
        np.testing.assert_allclose(
            batch[j], plant_step(pose[j], V[j], slip[j], TS, B, 5), atol=1e-13
        )


def test_arc_small_angle_limit():
    a = unicycle_arc([0.0, 0.0, 0.0], 1.0, 1e-12, 1.0)
    np.testing.assert_allclose(a, [1.0, 0.0, 1e-12], atol=1e-12)


def test_clip_tracks_and_plant_clips():
    np.testing.assert_array_equal(clip_tracks([3.0, -2.5], 2.0), [2.0, -2.0])
    clipped = plant_step([0, 0, 0], [3.0, 3.0], [0, 0], TS, B, 4, vmax=2.0)
    np.testing.assert_allclose(clipped, [2.0 * TS, 0, 0], atol=1e-15)


@pytest.mark.parametrize(
    "pose, V, slip",
    [([0.0, 0.0], [1.0, 1.0], [0.0, 0.0]), ([0.0, 0.0, 0.0], [1.0], [0.0, 0.0])],
)
def test_shape_errors(pose, V, slip):
    with pytest.raises(DimensionError):
        plant_step(pose, V, slip, TS, B)
