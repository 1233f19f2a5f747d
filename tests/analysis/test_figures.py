"""The robot's figures of in-process runs (tubempc.kinds.robot.paper_figures): files, sizes,
content, and the set measures."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from tubempc.kinds.robot import paper_figures as figures
from tubempc.robot.inputs import input_set_normals
from tubempc.sets import Polytope
from tubempc.studies import paper_scenario, run_controllers


@pytest.fixture(scope="module")
def scenario():
    return paper_scenario("smoke")


@pytest.fixture(scope="module")
def runs(scenario):
    return run_controllers(scenario, ("online", "offline", "lf"))


def _check_png(path, min_width=600):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert 10_000 < len(data) < 300_000, len(data)
    with Image.open(path) as img:
        w, h = img.size
        assert w >= min_width and h >= 300
        pixels = np.asarray(img.convert("L"), float)
    # something is drawn: not a blank canvas, and not mostly dark either
    assert pixels.std() > 10.0
    assert pixels.mean() > 150.0


def test_trajectories(runs, tmp_path):
    p = figures.plot_trajectories(runs, tmp_path / "a" / "traj.png")
    assert p == tmp_path / "a" / "traj.png"
    _check_png(p)


def test_errors_with_and_without_bounds(runs, scenario, tmp_path):
    _check_png(figures.plot_errors(runs, tmp_path / "e1.png", e_max=scenario.E_half))
    _check_png(figures.plot_errors(runs, tmp_path / "e2.png"))


def test_tracks(runs, scenario, tmp_path):
    _check_png(figures.plot_tracks(runs, tmp_path / "t.png", scenario.robot.v_track_max))


def test_tracks_marks_requests_beyond_the_limit(runs, tmp_path):
    # a limit below the requests: the figure still renders, with the crosses drawn
    _check_png(figures.plot_tracks(runs, tmp_path / "t.png", 0.5))


def test_tightened_sets(runs, scenario, tmp_path):
    p = figures.plot_tightened_sets(runs["online"], runs["offline"], scenario, tmp_path / "s.png")
    _check_png(p, min_width=1200)


def test_plot_run(runs, scenario, tmp_path):
    paths = figures.plot_run(runs["online"], scenario, tmp_path / "run")
    assert [p.name for p in paths] == [
        "online_trajectory.png",
        "online_errors.png",
        "online_tracks.png",
        "online_tube.png",
        "online_tightened_sets.png",
        "online_solver.png",
    ]
    for p in paths:
        _check_png(p)
    lf_paths = figures.plot_run(runs["lf"], scenario, tmp_path / "run")
    # no tube and no tightened sets for the LF controller
    assert [p.name for p in lf_paths] == [
        "lf_trajectory.png", "lf_errors.png", "lf_tracks.png", "lf_solver.png"]


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda r, s, p: figures.plot_trajectories({}, p), "non-empty"),
        (lambda r, s, p: figures.plot_errors([], p), "non-empty"),
        (lambda r, s, p: figures.plot_tightened_sets(r["lf"], r["lf"], s, p), "tightened"),
    ],
)
def test_bad_input(runs, scenario, tmp_path, call, match):
    with pytest.raises(ValueError, match=match):
        call(runs, scenario, tmp_path / "x.png")


def test_labels_say_when_curves_coincide(runs):
    labels = figures._labels({"online": runs["online"], "copy": runs["online"]}, "e")
    assert "on top of" in labels["copy"] and "on top of" not in labels["online"]
    labels = figures._labels({"online": runs["online"], "lf": runs["lf"]}, "e")
    assert "on top of" not in labels["lf"]


def test_box_volumes_against_polytope():
    b = np.array([[0.5, 0.4, 0.3, 0.5, 0.2, 0.3], [0.1, 0.1, 0.1, -0.2, 0.1, 0.1]])
    vol = figures.box_volumes(b)
    oracle = Polytope.from_box(-b[0, 3:], b[0, :3]).volume()
    assert vol[0] == pytest.approx(oracle, rel=1e-9)
    assert vol[1] == 0.0  # empty box (lower > upper in e_x)


def test_polygon_areas_parallelogram_oracle():
    # rows ±n1, ±n2 with offsets (b1, b2), (b3, b4): a parallelogram of area
    # (b1 + b2)(b3 + b4) / |det(n1, n2)|
    bw = 0.5
    H = input_set_normals(bw)[:4]  # [n1, -n1, n2, -n2]
    off = np.array([[1.0, 2.0, 0.5, 1.5]])
    det = abs(np.linalg.det(np.vstack([H[0], H[2]])))
    assert figures.polygon_areas(H, off)[0] == pytest.approx(3.0 * 2.0 / det, rel=1e-9)


def test_representative_step_is_the_median_volume():
    b = np.array([[v, 1, 1, v, 1, 1] for v in (0.1, 0.5, 0.3, 0.2, 0.4)], float)
    k = figures.representative_step(b)
    assert k == 2  # volumes ∝ 0.2, 1.0, 0.6, 0.4, 0.8 → median 0.6 at step 2


def test_a_figure_that_cannot_be_drawn_is_a_note():
    """One note helper for every kind's figures: the text, grey, centred, and no axes."""
    from tubempc.analysis.drawing import new_figure, note, png_bytes

    fig = note(new_figure((9.5, 2.0), 80), "tube: not drawn (no diagnostics)")
    (ax,) = fig.axes
    assert not ax.axison
    (text,) = ax.texts
    assert text.get_text() == "tube: not drawn (no diagnostics)"
    assert text.get_position() == (0.5, 0.5) and text.get_color() == "0.3"
    assert png_bytes(fig, 80)[:8] == b"\x89PNG\r\n\x1a\n"
