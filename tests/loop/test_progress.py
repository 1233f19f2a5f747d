"""tubempc.loop.progress: the reference waits for a stopped robot (pure, no network)."""

import pytest

from tubempc.loop.progress import PathProgress


def test_without_outages_the_reference_index_is_the_step():
    p = PathProgress(["r0", "r1"], steps=5)
    while p.running:
        assert p.ref_k == {"r0": p.k, "r1": p.k}
        p.step({"r0": False, "r1": False})
    assert p.k == 5 and p.ref_k == {"r0": 5, "r1": 5} and p.paused == {"r0": 0, "r1": 0}


def test_a_stopped_robot_pauses_its_reference_and_the_run_waits_for_it():
    p = PathProgress(["r0", "r1"], steps=4)
    p.step({"r0": False, "r1": False})
    p.step({"r0": True, "r1": False})  # r0 stopped: its reference stands still
    p.step({"r0": True, "r1": False})
    assert p.ref_k == {"r0": 1, "r1": 3}
    p.step({"r0": False, "r1": False})
    assert p.active() == ["r0"]  # r1 at its end; r0 still on its way
    while p.running:
        p.step({"r0": False})
    assert p.k == 6 and p.ref_k == {"r0": 4, "r1": 4} and p.paused == {"r0": 2, "r1": 0}


def test_a_run_whose_robot_never_moves_again_still_ends():
    p = PathProgress(["r0"], steps=3)
    while p.running:
        p.step({"r0": True})
    assert p.k == 6 and p.ref_k == {"r0": 0} and p.active() == ["r0"]
    with pytest.raises(ValueError):
        PathProgress(["r0"], steps=3, max_steps=2)
