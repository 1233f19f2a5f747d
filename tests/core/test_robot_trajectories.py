"""Reference generators and CSV input (tubempc.robot.trajectories)."""

import numpy as np
import pytest

from tubempc.controllers.base import ReferenceWindow
from tubempc.errors import ScenarioError
from tubempc.robot.model import plant_step
from tubempc.robot.trajectories import (
    V_MAX,
    V_MIN,
    Reference,
    agriculture,
    challenging,
    from_csv,
)

TS, B = 0.35, 0.5


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_challenging(seed):
    ref = challenging(seed, TS, B)
    assert 70 * 0.85 <= ref.total_distance_m <= 70 * 1.15
    assert abs(ref.total_distance_m - 70.0) < 1.0
    for v in (ref.v_r, ref.v_l):
        assert v.min() >= V_MIN and v.max() <= V_MAX
        assert v.min() < V_MIN + 0.02 and v.max() > V_MAX - 0.02  # sweeps the whole range
        assert np.all(np.diff(v) != 0.0)  # never constant
        # continuously varying: small steps between samples
        assert np.abs(np.diff(v)).max() < 0.2
    # direction always changing: ω = 0 only at isolated samples
    omega = (ref.v_r - ref.v_l) / B
    assert np.mean(np.abs(omega) < 1e-3) < 0.02
    np.testing.assert_allclose(ref.pose[0], [0, 0, 0])


@pytest.mark.parametrize("seed", [0, 3])
def test_agriculture(seed):
    ref = agriculture(seed, TS, B)
    assert 160 * 0.85 <= ref.total_distance_m <= 160 * 1.15
    for v in (ref.v_r, ref.v_l):
        assert v.min() >= V_MIN and v.max() <= V_MAX
    # straight rows (v_r = v_l) alternating with four U-turns of exactly π each
    omega = (ref.v_r - ref.v_l) / B
    turning = np.abs(omega) > 1e-9
    starts = np.flatnonzero(np.diff(turning.astype(int)) == 1)
    assert starts.size == 4
    assert ref.pose[-1, 2] == pytest.approx(0.0, abs=1e-9)  # +π, -π, +π, -π
    assert np.mean(~turning) > 0.6
    # smooth: no jumps in the track velocities larger than a ramp step
    assert np.abs(np.diff(ref.v_r)).max() < 0.15


def test_determinism_by_seed():
    a, b = challenging(5, TS, B), challenging(5, TS, B)
    np.testing.assert_array_equal(a.pose, b.pose)
    assert not np.array_equal(challenging(6, TS, B).v_r[:50], a.v_r[:50])
    np.testing.assert_array_equal(agriculture(2, TS, B).v_r, agriculture(2, TS, B).v_r)


def test_reference_is_exactly_followed_by_the_zoh_plant():
    ref = challenging(0, TS, B)
    pose = ref.pose[0]
    for k in range(40):
        pose = plant_step(pose, [ref.v_r[k], ref.v_l[k]], [0.0, 0.0], TS, B, 10)
    np.testing.assert_allclose(pose, ref.pose[40], atol=1e-7)


def test_distance_is_cumulative_speed():
    ref = agriculture(0, TS, B)
    seg = np.hypot(*np.diff(ref.pose[:, :2], axis=0).T)
    assert np.all(seg <= np.diff(ref.distance_m) + 1e-12)  # chord <= arc
    assert ref.distance_m[-1] == pytest.approx(seg.sum(), rel=1e-3)


def test_window_and_padding():
    ref = challenging(0, TS, B)
    w = ref.window(10, 3)
    assert isinstance(w, ReferenceWindow) and w.horizon == 3
    np.testing.assert_array_equal(w.pose, ref.pose[10:14])
    np.testing.assert_array_equal(w.v_l, ref.v_l[10:14])
    T = len(ref)
    w = ref.window(T - 2, 4)
    assert w.pose.shape == (5, 3)
    np.testing.assert_array_equal(w.pose[1:], np.repeat(ref.pose[-1:], 4, axis=0))
    np.testing.assert_array_equal(w.v_r[1:], np.full(4, ref.v_r[-1]))
    with pytest.raises(ValueError):
        ref.window(-1, 2)


def test_reference_is_immutable():
    ref = challenging(0, TS, B)
    with pytest.raises(ValueError):
        ref.v_r[0] = 1.0


def test_csv_round_trip(tmp_path):
    ref = challenging(2, TS, B)
    path = tmp_path / "ref.csv"
    ref.to_csv(path)
    back = from_csv(path, TS, B)
    np.testing.assert_array_equal(back.v_r, ref.v_r)
    np.testing.assert_array_equal(back.t, ref.t)
    np.testing.assert_allclose(back.pose, ref.pose, atol=1e-12)


def test_csv_resampled_on_the_grid(tmp_path):
    path = tmp_path / "coarse.csv"
    path.write_text("t,v_r,v_l\n0,0.5,0.5\n7,1.0,0.5\n")
    ref = from_csv(path, TS, B)
    assert len(ref) == 21
    np.testing.assert_allclose(ref.v_r, 0.5 + 0.5 * ref.t / 7.0)


def test_csv_waypoints(tmp_path):
    path = tmp_path / "wp.csv"
    path.write_text("x,y\n0,0\n10,0\n10,10\n0,10\n")
    ref = from_csv(path, TS, B, speed=0.8)
    assert ref.v_r.min() >= V_MIN and ref.v_r.max() <= V_MAX
    assert ref.v_l.min() >= V_MIN and ref.v_l.max() <= V_MAX
    assert np.hypot(*(ref.pose[-1, :2] - [0.0, 10.0])) < 0.5  # reaches the last waypoint
    assert 28.0 < ref.total_distance_m < 31.0
    # passes near the corner-free parts of the path: y ≈ 0 at x = 5 on the first leg
    first = ref.pose[ref.pose[:, 0] < 8.0][:20]
    assert np.abs(first[:, 1]).max() < 0.05


@pytest.mark.parametrize(
    "text, field",
    [
        ("t,v_r\n0,0.5\n1,0.5\n", "v_l"),
        ("x,z\n0,0\n1,1\n", "y"),
        ("a,b\n1,2\n", "t"),
        ("t,v_r,v_l\n0,0.5,0.5\n1,abc,0.5\n", "v_r"),
        ("t,v_r,v_l\n0,0.5,0.5\n1,0.5,nan\n", "v_l"),
        ("t,v_r,v_l\n0,0.5,0.5\n1,2.0,0.5\n", "v_r"),
        ("t,v_r,v_l\n0,0.5,0.5\n0,0.5,0.5\n", "t"),
        ("t,v_r,v_l\n0,0.5,0.5\n", "t"),
        ("x,y\n0,0\n0,0\n", "x"),
        ("", "csv"),
    ],
)
def test_bad_csv(tmp_path, text, field):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        from_csv(path, TS, B)
    assert info.value.field == field


def test_missing_csv(tmp_path):
    with pytest.raises(ScenarioError, match="not found") as info:
        from_csv(tmp_path / "nope.csv", TS, B)
    assert info.value.field == "csv"


def test_reference_shape_checks():
    with pytest.raises(ValueError, match="pose"):
        Reference(np.zeros(3), np.zeros((3, 2)), np.zeros(3), np.zeros(3), np.zeros(3))


def _far_waypoints(n: int, gap_m: float) -> str:
    return "x,y\n" + "".join(f"{i * gap_m},{(i % 2) * gap_m}\n" for i in range(n))


@pytest.mark.parametrize("make, match", [
    (lambda: challenging(0, TS, B, distance_m=1e6), "shorter distance_m or a longer Ts"),
    (lambda: challenging(0, 1e-6, B), "longer Ts"),
    (lambda: agriculture(0, TS, B, distance_m=1e6), "shorter distance_m or a longer Ts"),
    (lambda: agriculture(0, 1e-6, B), "longer Ts"),
    (lambda: from_csv("t.csv", TS, B, text="t,v_r,v_l\n0,1,1\n1e9,1,1\n"), "times of t.csv"),
    (lambda: from_csv("w.csv", TS, B, text="x,y\n0,0\n1e7,0\n"), "waypoints of w.csv"),
    (lambda: from_csv("w.csv", TS, B, text=_far_waypoints(2001, 3.0)), "segments"),
])  # fmt: skip
def test_a_reference_beyond_its_bound_is_refused_before_it_is_made(make, match):
    """A run's announcement is built by every process that reads it: one describing a
    reference of more than MAX_SAMPLES samples (or a pursuit too long to follow) is refused,
    naming what makes it so, before its arrays exist (a 1e6 m reference at 0.35 s would be
    ~4 million samples, at Ts = 1e-6 s of the default 70 m ~1e8)."""
    with pytest.raises(ScenarioError, match=match) as info:
        make()
    assert info.value.field == "trajectory" and "more than" in str(info.value)


def test_the_largest_reference_allowed_is_made():
    from tubempc.robot.trajectories import MAX_SAMPLES

    ref = challenging(0, TS, B, distance_m=0.7 * MAX_SAMPLES * TS * 0.5 * (V_MIN + V_MAX))
    assert 0.5 * MAX_SAMPLES < len(ref) <= MAX_SAMPLES
