"""Replay: rerunning the controller offline on a lockstep demo gives its commands exactly, and
publishing a recording onto a router reaches a subscriber."""

import json
import subprocess
import sys
import threading
import time

import pytest

from services import bus, replay
from services.launcher import DemoOptions, free_port, run_demo
from tubempc.analysis import load

pytestmark = pytest.mark.network


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay_demo")
    result = run_demo(DemoOptions(scenario="smoke", out=str(out), timeout_s=120, report=False))
    assert result["ok"], result
    return out / "run.mcap"


def test_check_reproduces_the_lockstep_commands_exactly(demo):
    result = replay.check(demo)
    assert result["controller"] == "online" and result["design_hash_matches"]
    assert result["artefact"].endswith("design.json")
    r0 = result["robots"]["r0"]
    assert r0["steps"] == 19 and r0["resets"] == []
    assert result["max_abs_diff"] == 0.0


def test_check_cli(demo):
    out = subprocess.run(
        [sys.executable, "-m", "services", "replay", str(demo), "--check", "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["max_abs_diff"] == 0.0


def test_check_sees_a_different_controller(demo):
    result = replay.check(demo, controller="lf")
    assert result["max_abs_diff"] > 1e-6  # LF answers the same states differently


def _router_and_counter(endpoint):
    """A router session and a subscriber session counting samples per key."""
    router = bus.open_session(bus.make_config("router", listen=[endpoint]))
    router_session = router.__enter__()
    client = bus.open_session(bus.make_config("client", connect=[endpoint]))
    session = client.__enter__()
    counts: dict = {}
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            key = str(sample.key_expr)
            counts[key] = counts.get(key, 0) + 1

    sub = session.declare_subscriber("tubempc/**", on_sample)

    def close():
        sub.undeclare()
        client.__exit__(None, None, None)
        router.__exit__(None, None, None)

    return router_session, counts, lock, close


def _wait_for(counts, lock, total, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with lock:
            if sum(counts.values()) >= total:
                return
        time.sleep(0.02)


def test_replay_publishes_onto_a_router(demo):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    _router, counts, lock, close = _router_and_counter(endpoint)
    try:
        conf = bus.make_config("client", connect=[endpoint])
        stats = replay.main(conf, demo, fast=True, wait_subscribers_s=5.0)
        expected = load(demo).report.channels
        assert stats.matched and stats.published == sum(expected.values())
        _wait_for(counts, lock, stats.published)
        with lock:
            assert counts == expected  # every recorded message arrived, on its own key
    finally:
        close()


def test_replay_keeps_the_recorded_timing_and_selects_topics(demo):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    _router, counts, lock, close = _router_and_counter(endpoint)
    try:
        conf = bus.make_config("client", connect=[endpoint])
        speed = 4.0
        stats = replay.main(conf, demo, speed=speed, topics=["tubempc/*/state"],
                            wait_subscribers_s=5.0)  # fmt: skip
        assert set(stats.channels) == {"tubempc/r0/state"} and stats.published == 20
        # the recorded gaps are kept (scaled): replay cannot be faster than them. No upper bound:
        # a loaded machine may make it slower, and that is not a fault of the replay.
        assert stats.duration_s >= 0.95 * stats.recorded_span_s / speed
        _wait_for(counts, lock, 20)
        with lock:
            assert counts == {"tubempc/r0/state": 20}
    finally:
        close()


def test_check_cli_exits_1_beyond_the_tolerance(demo):
    # LF answers the recorded online run's states differently: beyond any small tolerance
    argv = [sys.executable, "-m", "services", "replay", str(demo), "--check", "--controller", "lf"]
    out = subprocess.run(argv + ["--tolerance", "1e-6"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 1 and "--tolerance" in out.stderr, out.stderr
    out = subprocess.run(argv + ["--tolerance", "1e9"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
