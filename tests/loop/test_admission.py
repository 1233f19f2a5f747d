"""tubempc.loop.admission: the run's own bounds on the step index (pure, no network)."""

from __future__ import annotations

import pytest

from tubempc.errors import MessageError
from tubempc.loop.admission import MAX_STEP_JUMP, StepFilter


def _answer(f: StepFilter, robot: str, k: int) -> str:
    verdict = f.classify(robot, k)
    if verdict == "new":
        f.answered(robot, k)
    return verdict


def test_in_order_steps_are_new_duplicates_old():
    f = StepFilter(max_k=100)
    assert [_answer(f, "r0", k) for k in (0, 1, 2, 2, 1, 3)] == ["new"] * 3 + ["old"] * 2 + [
        "new"
    ]
    assert f.last("r0") == 3 and f.resyncs == 0


@pytest.mark.parametrize("k", [-1, 101, 10**9, 2**63 - 1])
def test_a_step_outside_the_run_is_refused(k):
    f = StepFilter(max_k=100)
    _answer(f, "r0", 0)
    with pytest.raises(MessageError) as info:
        f.classify("r0", k)
    assert info.value.field == "k"
    assert _answer(f, "r0", 1) == "new"  # nothing remembered of the refused one


def test_a_step_far_ahead_is_refused_then_a_stream_of_them_is_followed():
    f = StepFilter(max_k=10_000)
    _answer(f, "r0", 5)
    far = 5 + MAX_STEP_JUMP + 1
    with pytest.raises(MessageError, match="ahead"):
        f.classify("r0", far)
    assert _answer(f, "r0", 6) == "new"  # the real stream goes on
    # a controller cut off for long: the plant's states come back far ahead, in a row
    for k in (far + 10, far + 11):
        with pytest.raises(MessageError):
            f.classify("r0", k)
    assert _answer(f, "r0", far + 12) == "new" and f.resyncs == 1


def test_a_wrong_step_taken_costs_a_few_steps_only():
    """A state accepted ahead of the step in progress (within the jump) makes the real states
    'old'; three consecutive ones resynchronise the filter (the old code skipped them all)."""
    f = StepFilter(max_k=10_000)
    _answer(f, "r0", 3)
    assert _answer(f, "r0", 40) == "new"  # forged, within the jump
    assert [_answer(f, "r0", k) for k in (4, 5, 6, 7)] == ["old", "old", "new", "new"]
    assert f.last("r0") == 7 and f.resyncs == 1


def test_reordered_states_do_not_resynchronise():
    f = StepFilter(max_k=100)
    for k in range(10):
        _answer(f, "r0", k)
    assert [_answer(f, "r0", k) for k in (9, 8, 9, 7, 10)] == ["old"] * 4 + ["new"]
    assert f.resyncs == 0


def test_robots_are_independent_and_forget_starts_afresh():
    f = StepFilter(max_k=100)
    _answer(f, "r0", 50)
    assert _answer(f, "r1", 0) == "new"
    f.forget("r0")
    assert f.last("r0") is None and _answer(f, "r0", 0) == "new"


@pytest.mark.parametrize("old, new", [("tubempc.admission", "tubempc.loop.admission"),
                                      ("tubempc.progress", "tubempc.loop.progress"),
                                      ("tubempc.bench_burst", "tubempc.bench.burst"),
                                      ("tubempc.analysis.figures",
                                       "tubempc.kinds.robot.paper_figures"),
                                      ("tubempc.analysis.system_figures",
                                       "tubempc.kinds.system.paper_figures"),
                                      ("tubempc.analysis.system_plots",
                                       "tubempc.kinds.system.foxglove"),
                                      ("tubempc.systems.compare", "tubempc.kinds.system.compare"),
                                      ("tubempc.analysis.metrics", "tubempc.robot.metrics")])
def test_the_moved_modules_still_import_with_a_warning(old, new):
    import importlib
    import sys

    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=f"{old} moved to {new}"):
        moved = importlib.import_module(old)
    fresh = importlib.import_module(new)
    assert all(getattr(moved, name) is getattr(fresh, name) for name in fresh.__all__)


@pytest.mark.parametrize("old, name", [("tubempc.analysis.scene", n) for n in (
    "WORLD", "TF_TOPIC", "PATH_TOPIC", "BOUNDS_SCHEMA", "BOUNDS_JSON_SCHEMA", "scene_topic",
    "poses_topic", "reference_topic", "bounds_topic", "robot_topics")] + [
    ("tubempc.analysis.layout", n) for n in ("foxglove_layout", "write_layout", "SHIPPED")] + [
    ("tubempc.analysis", n) for n in ("RunArrays", "compute_metrics")])
def test_the_robot_s_moved_names_still_work_with_a_warning(old, name):
    import importlib

    new = "tubempc.robot.metrics" if old == "tubempc.analysis" else "tubempc.kinds.robot.foxglove"
    module, fresh = importlib.import_module(old), importlib.import_module(new)
    with pytest.warns(DeprecationWarning, match=f"{old}.{name} moved to {new}.{name}"):
        assert getattr(module, name) is getattr(fresh, name)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        module.nope  # noqa: B018 - the attribute's look-up is what is tested
