"""The benchmark runs end to end in a tiny mode and reports what it promises.

Never a wall-clock time or a ratio threshold here: the machine is shared and noisy. The
numbers themselves are in docs/performance.md.
"""

import json
import math

import pytest

from tubempc import bench


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    cache = tmp_path_factory.mktemp("design-cache")
    messages = []
    out = bench.run_bench(
        quick=True,
        horizons=(3,),
        progress=messages.append,
        steps=12,
        tube_reps=10,
        qp_samples=3,
        polytope_budget_s=5.0,
        design_reps=1,
        fleet_sizes=(1, 5),
        cache_dir=cache,
    )
    out["_messages"] = messages
    return out


def _positive_finite(x) -> bool:
    return isinstance(x, float) and math.isfinite(x) and x > 0


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_keys_and_json(result):
    for key in (
        "online_step_ms",
        "tube_ms",
        "polytope_ms",
        "tube_ratio_vs_polytope",
        "hull_ms",
        "tube_ratio_vs_hull",
        "qp_ms",
        "qp_condensed_vs_sparse",
        "qp_osqp_vs_piqp",
        "qp_clarabel_vs_piqp",
        "qp_max_diff",
        "design_ms",
        "fleet_step_us",
        "machine",
    ):
        assert key in result, key
    json.dumps({k: v for k, v in result.items() if k != "_messages"}, allow_nan=False)
    assert result["_messages"], "progress was never called"


def test_online_step_quantiles(result):
    q = result["online_step_ms"]["3"]
    assert _positive_finite(q["median"]) and _positive_finite(q["p99"])
    assert q["p99"] >= q["median"]
    assert result["online_ok_fraction"]["3"] > 0


def test_ratios_are_positive_finite(result):
    for key in (
        "tube_ratio_vs_polytope",
        "tube_ratio_vs_hull",
        "qp_condensed_vs_sparse",
        "qp_osqp_vs_piqp",
        "qp_clarabel_vs_piqp",
    ):
        assert _positive_finite(result[key]["3"]), key
    assert _positive_finite(result["tube_ms"]["3"])
    assert _positive_finite(result["design_ms"]["lmi"])
    assert _positive_finite(result["design_ms"]["omega"])


def test_routes_and_solvers_agree(result):
    # the three tube routes compute the same sets; the four QP routes the same inputs
    assert result["hull_max_diff"]["3"] < 1e-9
    assert result["polytope_max_diff"]["3"] < 1e-7
    diffs = result["qp_max_diff"]["3"]
    assert set(diffs) == {"piqp_sparse", "piqp_condensed", "osqp", "clarabel"}
    assert max(diffs.values()) <= bench.QP_AGREEMENT_TOL
    assert not any(result["qp_failed"]["3"].values())


def test_machine_is_read_at_run_time(result):
    m = result["machine"]
    assert m["cores"] and m["python"] and m["numpy"] and m["piqp"]


def test_table_mentions_every_horizon(result):
    text = bench.format_table(result)
    assert "step med ms" in text
    assert any(line.split()[:1] == ["3"] for line in text.splitlines())


def test_fleet_batch_agrees_with_one_by_one(result):
    for N in ("3", "10"):
        by_m = result["fleet_step_us"][N]
        assert set(by_m) == {"1", "5"}
        for v in by_m.values():
            assert _positive_finite(v["single_us"]) and _positive_finite(v["batch_us"])
            assert _positive_finite(v["ratio"])
            assert v["max_dV"] < 1e-6  # the same commands
    assert "fleet step" in bench.format_table(result)


def test_peer_route_agrees_or_is_reported_missing(result):
    if bench.peers._ampyc() is None:  # (scripts/setup installs it; a bare `pip install .` does not)
        assert result["peer_ms"] == "not installed"
        assert "not installed" in bench.format_table(result)
        return
    assert _positive_finite(result["peer_ms"]["3"])
    assert _positive_finite(result["tube_ratio_vs_peer"]["3"])
    assert result["peer_max_diff"]["3"] < 1e-6  # the same set, built the polytopic way


def test_the_peer_worker_bounds_a_hanging_call_and_passes_errors_on():
    """The peer's solves have no time bound of ours: a call that overruns is cut off (the
    worker is killed and replaced by the next call), an exception reaches the caller."""
    import time

    worker = bench.peers._PeerWorker(timeout_s=0.5, fn=time.sleep)
    try:
        assert worker(30) == "timeout"  # (a 30 s sleep would have returned None)
        assert worker(0) is None  # a fresh worker after the kill
        worker.fn = math.sqrt
        assert worker(4.0) == 2.0
        with pytest.raises(ValueError):
            worker(-1.0)
    finally:
        worker.close()


def test_the_service_s_step_is_timed_in_process_tight_paced_and_by_its_core():
    from tubempc.bench.burst import SyntheticFleet
    from tubempc.bench.core import bench_scenario, step_in_process
    from tubempc.robot.design import design_for

    scenario = bench_scenario()
    artefact, _ = design_for(scenario)
    times = step_in_process(scenario, artefact, SyntheticFleet(scenario), 6, 0.001)
    assert set(times) == {"tight", "paced", "core"}
    assert all(len(v) == 6 and all(_positive_finite(x) for x in v) for v in times.values())
