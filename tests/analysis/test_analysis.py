"""Recorded-run analysis: ``analyze`` and ``report`` on a real demo recording, truncated copies,
non-MCAP files and a file written by another MCAP writer."""

import base64
import json
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from services import analysis_commands
from services.launcher import DemoOptions, run_demo
from tubempc.analysis import load
from tubempc.analysis.load import check_recording, topic_matches
from tubempc.analysis.report import render_html, text_report, write_report
from tubempc.errors import RecordingError
from tubempc.robot.metrics import RunArrays, compute_metrics
from tubempc.wire import messages as m


def _cli(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "services", *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("analysis_demo")
    result = run_demo(DemoOptions(scenario="smoke", out=str(out), timeout_s=120, report=False))
    assert result["ok"], result
    return out / "run.mcap", result


def _truncated(src, dst, fraction=0.5):
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


@pytest.mark.network
def test_analyze_json_reproduces_the_demo_metrics_exactly(demo):
    path, result = demo
    out = _cli("analyze", str(path), "--json")
    assert out.returncode == 0, out.stderr
    obj = json.loads(out.stdout)
    assert obj["metrics"] == result["metrics"]  # the same numbers, bit for bit through JSON
    r0 = obj["per_robot"]["r0"]
    assert r0["steps"] == result["metrics"]["steps"] == 19
    assert r0["seq_gaps"] == {"state": 0, "cmd": 0, "diag": 0}
    lat = r0["loop_latency_ms"]
    assert lat["n"] == 19 and 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert r0["compute_time_ms"]["step"]["max"] == pytest.approx(
        result["metrics"]["step_time_ms"]["max"]
    )
    assert obj["channels"]["tubempc/r0/state"] == 20
    assert obj["recording"]["complete"] is True
    assert obj["events"]["restarts"] == 0 and obj["events"]["safe_stops"] == 0


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_analyze_table_and_out_dir(demo, tmp_path):
    path, result = demo
    out = _cli("analyze", str(path), "--out", str(tmp_path / "a"))
    assert out.returncode == 0, out.stderr
    assert "Metrics (as simulate --json)" in out.stdout and "loop latency" in out.stdout
    assert json.loads((tmp_path / "a" / "metrics.json").read_text()) == result["metrics"]
    assert sorted(p.name for p in (tmp_path / "a").glob("report_*.png"))


@pytest.mark.network
def test_truncated_recording_reads_partially_and_says_what_was_lost(demo, tmp_path):
    path, _ = demo
    cut = _truncated(path, tmp_path / "half.mcap")
    run = load(cut)
    full = load(path)
    assert not run.report.complete
    assert 0 < run.report.messages < full.report.messages
    assert run.report.error  # what stopped the reader
    summary = run.summary()
    assert summary["recording"]["complete"] is False
    out = _cli("analyze", str(cut))
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr
    assert "incomplete" in out.stderr and "lost" in out.stderr
    assert re.search(r"read \d+ messages", out.stderr)
    out = _cli("report", str(cut), "-o", str(tmp_path / "half.html"))
    assert out.returncode == 0, out.stderr
    assert "Incomplete recording" in (tmp_path / "half.html").read_text()


@pytest.mark.parametrize("fraction", [0.02, 0.1, 0.3, 0.7, 0.95, 0.999])
@pytest.mark.network
def test_truncated_anywhere_never_raises(demo, tmp_path, fraction):
    path, _ = demo
    cut = _truncated(path, tmp_path / f"cut{fraction}.mcap", fraction)
    run = load(cut)
    assert not run.report.complete
    text_report(run.summary())  # a table for any prefix of the file


@pytest.mark.parametrize(
    "content, match",
    [
        (None, "no such file"),
        (b"", "empty"),
        (b"hello, not a recording\n", "not an MCAP file"),
        (b"\x89MCA", "too short"),
    ],
)
def test_missing_or_non_mcap_file_is_a_clear_error(tmp_path, content, match):
    path = tmp_path / "x.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(RecordingError, match=match):
        check_recording(path)
    out = _cli("analyze", str(path), timeout=60)
    assert out.returncode == 1
    assert "Traceback" not in out.stderr and match in out.stderr


def test_a_file_from_another_mcap_writer_is_read(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    states = [
        m.State(
            robot="r0",
            seq=i,
            stamp_ns=1_000_000 * i,
            k=i,
            t=0.35 * i,
            pose=[0.1 * i, 0.0, 0.0],
            slip_measured=[0.1, 0.2],
            V_applied=[0.5, 0.5],
            status="ok",
        )  # fmt: skip
        for i in range(5)
    ]
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("tubempc.State", "jsonschema", json.dumps(
            m.schema_json(m.State)).encode())  # fmt: skip
        cid = w.register_channel("tubempc/r0/state", "msgpack", sid)
        for s in states:
            w.add_message(cid, log_time=s.stamp_ns + 10, data=m.encode(s),
                          publish_time=s.stamp_ns)  # fmt: skip
        w.finish()
    run = load(path)
    assert run.report.complete and run.report.messages == 5
    assert run.robots["r0"].pose.shape == (5, 3)
    assert run.robots["r0"].pose[4, 0] == pytest.approx(0.4)
    assert run.scenario is None  # no run info: the file does not describe its scenario
    summary = run.summary()
    assert summary["metrics"] is None and summary["recording"]["writer"].startswith("unknown")
    out = _cli("analyze", str(path), timeout=60)
    assert out.returncode == 0 and "no run info" in out.stderr
    out = _cli("analyze", str(path), "--json", "--scenario", "smoke", timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["metrics"]["steps"] == 0  # states only, no commands


@pytest.mark.network
@pytest.mark.slow  # every figure of a demo's report drawn (~4.5 s): the slow tier
def test_report_is_one_self_contained_page(demo, tmp_path):
    path, _ = demo
    out = _cli("report", str(path), "-o", str(tmp_path / "r.html"))
    assert out.returncode == 0, out.stderr
    text = (tmp_path / "r.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(images) >= 7
    assert all(base64.b64decode(i)[:8] == b"\x89PNG\r\n\x1a\n" for i in images)
    for heading in ("Trajectory and slip", "Tracking errors", "Track commands", "Tube size",
                    "Tightened sets", "Solver", "Loop latency", "Messages per channel",
                    "Events", "Recording"):  # fmt: skip
        assert f">{heading}</h2>" in text, heading
    assert "not drawn" not in text  # every figure was drawn
    # nothing outside the page: no script, no external stylesheet or image
    assert "<script" not in text.lower()
    assert not re.search(r'(src|href)="(https?:)?//', text)
    assert "<link" not in text.lower()


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_analyze_report_flag_and_python_api(demo, tmp_path):
    path, result = demo
    out = _cli("analyze", str(path), "--report", str(tmp_path / "a.html"), "--json")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "a.html").stat().st_size > 10_000
    run = load(path)
    assert run.metrics() == result["metrics"]
    assert render_html(run).startswith("<!DOCTYPE html>")
    assert write_report(run, tmp_path / "b.html").exists()


def test_a_recorded_run_is_the_kind_s_own_view_of_it(demo):
    """The robot's run from the plant's record is the SimResult an in-process run gives, and
    its RunArrays the metrics' (the kind reads its reference and tracking error, not RunLog);
    the old names still work for a release, with a warning; a record that does not say what
    it ran has no such view."""
    from tubempc.sim import SimResult

    path, result = demo
    run = load(path)
    view = run.recorded_run("r0")
    assert isinstance(view, SimResult) and view.source == "recording"
    arrays = view.run_arrays()
    assert isinstance(arrays, RunArrays) and arrays.e.shape == (19, 3)
    metrics = compute_metrics(arrays, e_max=run.scenario.E_half,
                              v_max=run.scenario.robot.v_track_max)  # fmt: skip
    assert {**metrics, "scenario": run.spec.name} == result["metrics"]
    assert run.agreement("r0") == {"checked": 19, "disagree": 0, "first_k": None,
                                   "max_diff": run.agreement("r0")["max_diff"]}  # fmt: skip
    with pytest.deprecated_call(match="recorded_run"):
        old = run.run_arrays("r0")
    assert np.array_equal(old.e, arrays.e) and np.array_equal(old.V_req, arrays.V_req)
    run.spec = None  # as a recording without its announcement reads
    with pytest.raises(RecordingError, match="what it ran is unknown"):
        run.recorded_run("r0")
    assert run.agreement("r0") is None
    with pytest.deprecated_call(match="recorded_run"):  # the fallback kind's: the commands'
        unannounced = run.run_arrays("r0")
    assert np.array_equal(unannounced.e, run.robots["r0"].e) and unannounced.e.shape == (19, 3)


def test_multi_robot_summary_and_figures_from_a_synthetic_recording(tmp_path):
    """Several robots, a skipped step and a fallback: the summary reports them."""
    from tubempc.scenario import load_scenario
    from tubempc.wire.recording import RecordingWriter

    scenario = load_scenario("smoke")
    path = tmp_path / "syn.mcap"
    t0 = time.time_ns()
    with RecordingWriter(path) as w:
        info = m.RunInfo(seq=0, stamp_ns=t0, scenario=scenario.to_dict(), robots=("a", "b"),
                         clock="lockstep")  # fmt: skip
        w.write("tubempc/run/info", m.encode(info), t0)
        for r in ("a", "b"):
            for k in range(6):
                st = m.State(robot=r, seq=k, stamp_ns=t0 + k * 10**6, k=k, t=0.35 * k,
                             pose=[0.01 * k, 0.0, 0.0], slip_measured=[0.1, 0.1],
                             V_applied=[0.5, 0.5], status="ok")  # fmt: skip
                w.write(f"tubempc/{r}/state", m.encode(st), st.stamp_ns + 1000)
                if r == "b" and k == 3:
                    continue  # a step without a command
                cmd = m.Command(robot=r, seq=k, stamp_ns=st.stamp_ns + 2000, k=k, V=[0.6, 0.6],
                                u=[0.0, 0.0], e=[0.001, 0.0, 0.0],
                                status="shifted" if k == 4 else "ok", step_time_ms=0.5,
                                design_hash="")  # fmt: skip
                w.write(f"tubempc/{r}/cmd", m.encode(cmd), st.stamp_ns + 3_000_000)
    run = load(path)
    s = run.summary()
    assert set(s["metrics"]["robots"]) == {"a", "b"}
    assert s["per_robot"]["b"]["unanswered_steps"] == [3]
    assert s["per_robot"]["a"]["fallback_steps"] == {"4": "shifted"}
    assert s["per_robot"]["b"]["seq_gaps"]["cmd"] == 1
    assert s["per_robot"]["a"]["loop_latency_ms"]["p50"] == pytest.approx(3.0)
    html = render_html(run)  # no diagnostics: those figures say so instead of failing
    assert "not drawn" not in html  # figures without diagnostics say so instead
    assert html.count("data:image/png;base64,") == 7


@pytest.mark.parametrize(
    "topic, pattern, ok",
    [
        ("tubempc/r0/state", "tubempc/*/state", True),
        ("tubempc/r0/cmd", "tubempc/*/state", False),
        ("tubempc/r0/cmd", "tubempc/**", True),
        ("tubempc/r12/cmd", "tubempc/r1$*/cmd", True),
        ("tubempc/x1/cmd", "tubempc/r$*/cmd", False),
        ("tubempc/events/plant", "tubempc/events/plant", True),
        ("tubempc/a/b/c", "tubempc/*", False),
    ],
)
def test_topic_patterns(topic, pattern, ok):
    assert topic_matches(topic, [pattern]) is ok
    assert topic_matches(topic, None)


def test_cli_wiring_is_present():
    import argparse

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    analysis_commands.add_subcommands(sub)
    a = p.parse_args(["replay", "x.mcap", "--fast", "--topics", "tubempc/*/state"])
    assert a.fast and a.topics == ["tubempc/*/state"]
    with pytest.raises(SystemExit):
        p.parse_args(["replay", "x.mcap", "--fast", "--speed", "2"])


def _fleet_recording(path, robots, worst, steps=6, unanswered=(), events=()):
    """A synthetic recording of ``robots`` (no diagnostics); ``worst`` tracks 20x worse; the
    steps ``unanswered`` of every robot get no command; ``events``: ``(service, kind, text)``
    recorded after the run."""
    from tubempc.scenario import load_scenario
    from tubempc.wire.recording import RecordingWriter

    scenario = load_scenario("smoke")
    t0 = time.time_ns()
    with RecordingWriter(path) as w:
        info = m.RunInfo(seq=0, stamp_ns=t0, scenario=scenario.to_dict(), robots=tuple(robots),
                         clock="realtime")  # fmt: skip
        w.write("tubempc/run/info", m.encode(info), t0)
        for j, r in enumerate(robots):
            for k in range(steps):
                st = m.State(robot=r, seq=k, stamp_ns=t0 + k * 10**6, k=k, t=0.35 * k,
                             pose=[0.01 * k, 0.001 * j, 0.0], slip_measured=[0.1, 0.1],
                             V_applied=[0.5, 0.5], status="ok")  # fmt: skip
                w.write(f"tubempc/{r}/state", m.encode(st), st.stamp_ns + 1000)
                if k in unanswered:
                    continue
                e = 0.02 if r == worst else 0.001
                cmd = m.Command(robot=r, seq=k, stamp_ns=st.stamp_ns + 2000, k=k, V=[0.6, 0.6],
                                u=[0.0, 0.0], e=[e, -e, 0.0], status="ok", step_time_ms=0.5,
                                design_hash="")  # fmt: skip
                w.write(f"tubempc/{r}/cmd", m.encode(cmd), st.stamp_ns + (2 + j) * 10**6)
        for i, (service, kind, text) in enumerate(events):
            ev = m.Event(seq=i, stamp_ns=t0 + 10**9 + i, service=service, kind=kind, text=text)
            w.write(f"tubempc/events/{service}", m.encode(ev), ev.stamp_ns)
    return load(path)


_DEEP = "[" * 3000
BAD_EVENT_TEXTS = [
    ("controller", "started", '{"controller": "online", "horizon": Infinity}'),
    ("controller", "started", '{"controller": "online", "horizon": 1e400}'),
    ("controller", "started", '{"controller": "online", "horizon": -3}'),
    ("controller", "started", '{"controller": "online", "horizon": true}'),
    ("controller", "started", '{"controller": ["x"], "horizon": "7"}'),
    ("controller", "started", '{"controller": "' + "x" * 300 + '", "horizon": 3}'),
    ("controller", "started", _DEEP),
    ("controller", "started", '{"horizon": ' + _DEEP + "}"),
    ("controller", "started", "[3]"),
    ("plant", "finished", '{"steps": 5, "safe_stops": Infinity}'),
    ("plant", "finished", '{"steps": 5, "safe_stops": "x"}'),
    ("plant", "finished", '{"steps": 5.5, "safe_stops": -1}'),
    ("plant", "finished", '{"steps": NaN}'),
    ("plant", "finished", _DEEP),
    ("plant", "finished", "{'steps': " + _DEEP + "}"),
]


@pytest.mark.parametrize("service,kind,text", BAD_EVENT_TEXTS,
                         ids=[f"{s}-{t[:24]}" for s, _, t in BAD_EVENT_TEXTS])  # fmt: skip
def test_one_bad_event_of_a_service_costs_the_analysis_nothing(tmp_path, service, kind, text):
    """A service's event text is what it published: a text that is no JSON object of finite
    values, nested past the parser or of the wrong types is no information — the run is
    analysed, reported and summarised as without it (the controller and horizon unknown, the
    safe stops counted from the events), and ``--json`` stays strict JSON."""
    good = ("controller", "started", '{"controller": "online", "horizon": 4}')
    run = _fleet_recording(tmp_path / "run.mcap", ["r0"], "r0", events=[good, (service, kind,
                                                                              text)])  # fmt: skip
    summary = run.summary()
    json.dumps(summary, allow_nan=False)
    assert (run.controller, run.horizon) == ("online", 4)  # (the good event's; none taken)
    assert summary["events"]["safe_stops"] == 0
    assert summary["coverage"]["last_k"] in (None, 5)  # (a count of steps where one is)
    assert "r0" in text_report(summary)


def test_a_report_is_drawn_past_every_bad_event_at_once(tmp_path):
    run = _fleet_recording(tmp_path / "run.mcap", ["r0"], "r0", events=BAD_EVENT_TEXTS)
    assert (run.controller, run.horizon) == ("unknown", 0)
    page = render_html(run)
    assert page.startswith("<!DOCTYPE html>") and "<img" in page


def test_a_fleet_report_draws_the_fleet_grey_and_names_the_worst_robot(tmp_path):
    """Beyond the palette (7 robots) the figures draw every robot grey under one legend entry
    and the worst-tracking robot in colour; the tables get one row per robot; robots are in
    natural order (r2 before r10)."""
    from tubempc.analysis import report
    from tubempc.kinds.robot import figures as rf

    robots = [f"r{j}" for j in range(12)]
    run = _fleet_recording(tmp_path / "fleet.mcap", robots, worst="r10")
    rec = rf.recorded_runs(run)
    pen = rf.Pens(rec.runs, rec.frame.E_half)
    assert pen.fleet and pen.worst == "r10"
    assert pen.names == robots  # natural order

    def legend(fig, name):
        return [t.get_text() for t in getattr(rf, name)(fig.runs, fig.frame).axes[0]
                .get_legend().get_texts()]  # fmt: skip

    assert legend(rec, "fig_errors") == ["other robots (11)", "r10 (largest error)"]
    lat = rf.fig_latency(run).axes[0].get_legend().get_texts()
    assert [t.get_text().split(":")[0] for t in lat] == ["12 robots", "worst robot r11"]
    head, rows = report._fleet_table(*report._metric_rows(run.summary()))
    assert head[0] == "robot" and [r[0] for r in rows] == robots
    text = text_report(run.summary())
    assert "r10 " in text and "robot  steps" in text
    html = render_html(run)
    assert "not drawn" not in html and html.count("data:image/png;base64,") == 7
    # a small fleet keeps one colour and one legend entry per robot (and per kind of mark)
    few = _fleet_recording(tmp_path / "few.mcap", ["b", "a"], worst="b", steps=8,
                           unanswered=(2, 3, 5))  # fmt: skip
    few = rf.recorded_runs(few)
    assert not rf.Pens(few.runs, few.frame.E_half).fleet
    assert legend(few, "fig_errors") == ["a", "b"]
    tracks = legend(few, "fig_tracks")
    assert [t for t in tracks if "no command" in t] == ["a: no command (3)", "b: no command (3)"]
    many = _fleet_recording(tmp_path / "many.mcap", robots, worst="r3", unanswered=(2,))
    tracks = legend(rf.recorded_runs(many), "fig_tracks")
    assert [t for t in tracks if "no command" in t] == ["no command (12 robot-steps)"]


# ----------------------------------------------------------------------------- the truth
def _lying_recording(path):
    """A run whose record is full of lies, as an attacker on an open bus left it: a forged
    RunInfo (10x the state box) before the plant's own; commands pre-published for every step
    claiming a tiny error (the plant refused them: they are not what it applied); the plant's
    states, whose poses drift to 1.4 m off the reference; the real controller's commands,
    applied (the states name them by digest)."""
    import dataclasses as dc

    import numpy as np

    from tubempc.robot.error import tracking_error
    from tubempc.scenario import build_reference, load_scenario
    from tubempc.wire import keys
    from tubempc.wire import recording as rec

    smoke = load_scenario("smoke")
    ref = build_reference(smoke)
    nonce = "5eed0000cafe0001"
    big = dc.replace(smoke, sets=dc.replace(smoke.sets, E=tuple(10 * x for x in smoke.sets.E)))
    forged_info = m.RunInfo(seq=0, stamp_ns=1, scenario=big.to_dict(), robots=("r0",),
                            clock="lockstep", run="f0f0f0f0f0f0f0f0")  # fmt: skip
    info = m.RunInfo(seq=0, stamp_ns=2, scenario=smoke.to_dict(), robots=("r0",),
                     clock="lockstep", run=nonce)  # fmt: skip
    t = [1_000]

    def put(w, key, msg):
        t[0] += 1_000_000
        w.write(key, m.encode(msg), t[0], t[0], msg.seq)

    T = 19

    def lie(w, k):  # pre-published for the next step: first on the record
        put(w, keys.cmd("r0"), m.Command(
            robot="r0", seq=k, stamp_ns=t[0], k=k, V=[0.5, 0.5], u=[0, 0],
            e=[1e-4, 1e-4, 1e-4], status="ok", step_time_ms=0.1, design_hash="x", run=nonce))

    with rec.RecordingWriter(path) as w:
        put(w, keys.RUN_INFO, forged_info)
        put(w, keys.RUN_INFO, info)
        lie(w, 0)
        applied = ""
        for k in range(T + 1):
            off = 1.4 * k / T  # drifting off the path
            pose = ref.pose[k] + np.array([0.0, off, 0.0])
            put(w, keys.state("r0"), m.State(
                robot="r0", seq=k, stamp_ns=t[0], k=k, t=0.35 * k, pose=pose,
                slip_measured=[0.1, 0.1], V_applied=[0.2, 0.2],
                status="done" if k == T else "ok", run=nonce, applied=applied, ref_k=k))
            if k < T:
                e = tracking_error(pose, ref.pose[k])
                cmd = m.Command(robot="r0", seq=k, stamp_ns=t[0], k=k, V=[0.2, 0.2],
                                u=[0, 0], e=e, status="ok", step_time_ms=1.0,
                                design_hash="real", run=nonce)  # fmt: skip
                put(w, keys.cmd("r0"), cmd)
                applied = m.command_digest(cmd)
                if k + 1 < T:
                    lie(w, k + 1)
    return T


def test_the_analysis_tells_the_truth_of_a_lying_recording(tmp_path):
    """Metrics come from the plant's own states against the reference of the verified
    announcement (the RunInfo whose nonce the states carry), with the commands the plant says
    it applied; the rest are reported as not applied, the other RunInfo as a conflict, and
    the command key as having more than one publisher. (Before: the first command per step
    and the first RunInfo: a max error of 0.1 mm, no violation.)"""
    path = tmp_path / "lies.mcap"
    T = _lying_recording(path)
    run = load(path)
    assert run.run_info.run == "5eed0000cafe0001" and len(run.run_info_conflicts()) == 1
    met = run.metrics()
    assert met["steps"] == T
    mx = met["max_abs_error"]
    assert max(mx["longitudinal_m"], mx["lateral_m"]) > 0.9  # the plant's states, not 1e-4
    assert met["constraint_violations"]["state"] > 0  # against E of the verified scenario
    r0 = run.robots["r0"]
    assert {c.design_hash for c in r0._sorted_commands()} == {"real"}
    assert len(r0.not_applied()) == T and all(c.design_hash == "x" for c in r0.not_applied())
    summary = run.summary()
    assert summary["integrity"]["commands_not_applied"] == T
    assert summary["integrity"]["run_info_conflicts"] == 1
    assert summary["integrity"]["multiple_publishers"] == {"tubempc/r0/cmd": 2}
    assert "tubempc/r0/state" not in summary["integrity"]["multiple_publishers"]
    text = text_report(summary)
    assert "2 publishers" in text and "run info(s) other than the verified one" in text


def test_a_restarted_publisher_is_a_successor_not_a_second_one():
    from tubempc.analysis.load import publisher_streams

    one = [(t, t, b"a%d" % t) for t in range(10)]
    restarted = one + [(20 + t, t, b"b%d" % t) for t in range(5)]  # seq from 0 again, later
    duplicated = one + [(11, 3, b"a3"), (12, 2, b"a2")]  # old ones re-sent: the same bytes
    interleaved = one + [(t + 0.5, t, b"x%d" % t) for t in range(10)]
    assert publisher_streams(one) == 1
    assert publisher_streams(restarted) == 1
    assert publisher_streams(duplicated) == 1
    assert publisher_streams(interleaved) == 2
    assert publisher_streams([]) == 0


def test_made_up_agent_ids_are_no_agents_of_the_run(tmp_path):
    """Trust, second round, finding 4: 50 000 made-up robot ids gave "48 920 robots", 1.2 GB
    and a 43 MB demo.json. The run's agents are the ones its plant announced; any other id is
    counted (ids, messages, the first few named) and never analysed."""
    import numpy as np

    from tubempc.scenario import load_scenario
    from tubempc.wire.recording import RecordingWriter

    path = tmp_path / "run.mcap"
    sc, t0, run = load_scenario("smoke"), 1_700_000_000_000_000_000, "a" * 16
    with RecordingWriter(path) as w:
        w.write("tubempc/run/info", m.encode(m.RunInfo(seq=0, stamp_ns=t0, scenario=sc.to_dict(),
                robots=("r0",), clock="lockstep", run=run)), t0)  # fmt: skip
        for k in range(3):
            st = m.State(robot="r0", seq=k, stamp_ns=t0 + k, k=k, t=0.35 * k, pose=np.zeros(3),
                         slip_measured=np.zeros(2), V_applied=np.zeros(2), status="ok", run=run)
            w.write("tubempc/r0/state", m.encode(st), t0 + 10 * k, sequence=k)
        for i in range(300):
            st = m.State(robot=f"x{i}", seq=0, stamp_ns=t0, k=0, t=0.0, pose=np.ones(3),
                         slip_measured=np.zeros(2), V_applied=np.zeros(2), status="ok", run=run)
            w.write(f"tubempc/x{i}/state", m.encode(st), t0 + 100 + i, sequence=i)
    rec = load(path)
    assert set(rec.robots) == {"r0"} and len(rec.robots["r0"].states) == 3
    summary = rec.summary()
    foreign = summary["integrity"]["foreign_agents"]
    assert (foreign["ids"], foreign["messages"]) == (300, 300)
    assert foreign["first"][:3] == ["x0", "x1", "x2"] and len(foreign["first"]) == 20
    assert list(summary["per_robot"]) == ["r0"]


def test_the_plant_s_closing_statistics_are_read_as_json_and_as_older_literals():
    """The plant writes its closing statistics as JSON (`true`, `null` included); an older
    plant wrote a Python literal. Both are read; anything else is no statistics."""
    from tubempc.analysis.load import RunLog

    rec = RunLog(path="x", report=None, spec=None, run_info=None, robots={}, events=[],
                 controller="", horizon=0, counts={})  # fmt: skip

    def finished(text):
        rec.events = [m.Event(seq=0, stamp_ns=1, service="plant", kind="finished", text=text)]
        return rec.plant_stats()

    assert finished('{"steps": 3, "ok": true, "why": null}') == {"steps": 3, "ok": True,
                                                                  "why": None}  # fmt: skip
    assert finished("{'steps': 3, 'safe_stops': 0}") == {"steps": 3, "safe_stops": 0}
    assert finished("steps: 3") is None and finished("[1, 2]") is None


def test_states_beyond_the_run_or_of_another_run_are_no_steps(tmp_path):
    """Trust, second round, finding 4: `k = 10⁹` and `2³¹−1` appeared as unanswered steps,
    and a second stream's states were analysed. The steps of a run are its plant's states
    (its nonce) within the controller's own bound on `k`."""
    import numpy as np

    from tubempc.scenario import load_scenario
    from tubempc.wire.recording import RecordingWriter

    path = tmp_path / "run.mcap"
    sc, t0, run = load_scenario("smoke"), 1_700_000_000_000_000_000, "a" * 16

    def state(k, seq, nonce, pose=0.0):
        return m.State(robot="r0", seq=seq, stamp_ns=t0 + seq, k=k, t=0.35 * min(k, 100),
                       pose=np.full(3, pose), slip_measured=np.zeros(2), V_applied=np.zeros(2),
                       status="ok", run=nonce)  # fmt: skip

    with RecordingWriter(path) as w:
        w.write("tubempc/run/info", m.encode(m.RunInfo(seq=0, stamp_ns=t0, scenario=sc.to_dict(),
                robots=("r0",), clock="lockstep", run=run)), t0)  # fmt: skip
        for i, (k, nonce, pose) in enumerate([(0, run, 0.0), (1, run, 0.0), (10**9, run, 9.0),
                                              (2**31 - 1, run, 9.0), (5, "f" * 16, 9.0)]):
            w.write("tubempc/r0/state", m.encode(state(k, i, nonce, pose)), t0 + 10 * i,
                    sequence=i)  # fmt: skip
    r0 = load(path).robots["r0"]
    assert sorted(r0.run_states()) == [0, 1]
    assert r0.unanswered_steps() == [0, 1]  # (no command was recorded for either)
    assert list(r0.state_k) == [0, 1]


def _rewritten(src, dst, keep):
    """``src``'s messages for which ``keep(topic, payload)`` holds, written again to ``dst``."""
    from mcap.reader import make_reader

    from tubempc.wire.recording import RecordingWriter

    with open(src, "rb") as f, RecordingWriter(dst) as w:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if keep(channel.topic, message.data):
                w.write(channel.topic, message.data, message.log_time)
    return dst


@pytest.mark.network
def test_a_record_with_a_hole_or_without_the_plant_s_end_does_not_vouch_for_the_run(
    demo, tmp_path
):
    """Issue 24's second finding: a recording far from the plant lost 44 states in a link
    cut and still said "complete: yes". Complete as a file is not the whole run: the
    coverage names the hole, and a record without the plant's closing statistics cannot
    vouch for the run's end."""
    path, result = demo
    whole = load(path).coverage()
    steps = load(path).plant_stats()["steps"]
    assert load(path).robots["r0"].loop_latency_source == "plant"  # (the plant stamps)
    assert whole == {"vouches": True, "last_k": steps, "missing": [], "missing_states": 0,
                     "reasons": [], "text": f"every step of every agent (k 0 to {steps})"}

    def not_5_to_9(topic, data):
        return not (topic.endswith("/state") and 5 <= m.decode(data, m.State).k <= 9)

    holed = load(_rewritten(path, tmp_path / "holed.mcap", not_5_to_9))
    cov = holed.coverage()
    assert holed.report.complete and not cov["vouches"]
    assert cov["missing"] == [{"agent": "r0", "states": 5, "from_k": 5, "to_k": 9}]
    assert cov["text"] == "incomplete: 5 states of r0 missing between k 5 and 9"
    out = _cli("analyze", str(tmp_path / "holed.mcap"))
    assert out.returncode == 0, out.stderr
    assert "file complete           yes" in out.stdout
    assert "the whole run           NO, incomplete: 5 states of r0 missing" in out.stdout

    def no_end(topic, data):
        is_event = topic.startswith("tubempc/events/")
        return not (is_event and m.decode(data, m.Event).kind == "finished")

    cut = load(_rewritten(path, tmp_path / "cut.mcap", no_end)).coverage()
    assert not cut["vouches"] and cut["missing"] == [] and cut["last_k"] is None
    assert "no closing statistics of the plant" in cut["text"]
    html = tmp_path / "holed.html"
    write_report(holed, html)
    assert "The record does not hold the whole run." in html.read_text()


def test_the_loop_latency_is_the_plant_s_own_wherever_the_recording_was_made(tmp_path):
    """Issue 24: a recorder behind a slow link timed the loop at 23.8 ms where the robot saw
    44.5. With the plant's stamp of each applied command's arrival (``State.applied_ns``) the
    latency is the plant's, whatever the recorder's clock and place; without it, the
    recorder's."""
    import numpy as np

    from tubempc.scenario import load_scenario
    from tubempc.wire.recording import RecordingWriter

    sc, t0, run = load_scenario("smoke"), 1_700_000_000_000_000_000, "a" * 16
    loop_ms = [7.0, 12.5, 30.0, 9.25, 44.5]

    def write(path, stamped):
        with RecordingWriter(path) as w:
            w.write("tubempc/run/info", m.encode(m.RunInfo(
                seq=0, stamp_ns=t0, scenario=sc.to_dict(), robots=("r0",), clock="lockstep",
                run=run)), t0)  # fmt: skip
            prev = ""
            for k in range(len(loop_ms) + 1):
                stamp = t0 + k * 350_000_000
                st = m.State(robot="r0", seq=k, stamp_ns=stamp, k=k, t=0.35 * k,
                             pose=np.zeros(3), slip_measured=np.zeros(2),
                             V_applied=np.zeros(2), status="ok", run=run,
                             applied=prev)  # fmt: skip
                if stamped and k:
                    st = m.with_arrival(st, stamp - 350_000_000 + int(loop_ms[k - 1] * 1e6))
                w.write("tubempc/r0/state", m.encode(st), stamp + 5_000_000, sequence=k)
                if k == len(loop_ms):
                    break
                cmd = m.Command(robot="r0", seq=k, stamp_ns=stamp + 1_000_000, k=k,
                                V=[0.1, 0.1], u=[0.0, 0.0], e=[0.0, 0.0, 0.0], status="ok",
                                step_time_ms=0.5, design_hash="", run=run)  # fmt: skip
                prev = m.command_digest(cmd)
                # a far recorder: each command logged 20 ms after it was sent
                w.write("tubempc/r0/cmd", m.encode(cmd), stamp + 21_000_000, sequence=k)
        return load(path).robots["r0"]

    near = write(tmp_path / "plant.mcap", stamped=True)
    k, ms = near.loop_latency_by_step()
    assert near.loop_latency_source == "plant"
    assert list(k) == list(range(len(loop_ms))) and np.allclose(ms, loop_ms, atol=1e-6)
    far = write(tmp_path / "far.mcap", stamped=False)
    assert far.loop_latency_source == "recorder"
    assert np.allclose(far.loop_latency_ms(), 21.0)


def test_what_the_plant_applied_is_found_again_when_the_record_changes():
    """``RobotLog.applied`` keeps what it found (every array of a robot asks it, and it
    digests every command) for as long as the run, the bound and the lists are the same."""
    from tubempc.analysis.load import RobotLog

    def state(k, applied):
        return m.State(robot="r0", seq=k, stamp_ns=1, k=k, t=0.35 * k, pose=[0, 0, 0],
                       slip_measured=[0, 0], V_applied=[0, 0], status="ok", run="n1",
                       applied=applied, ref_k=k)  # fmt: skip

    def cmd(k, V):
        return m.Command(robot="r0", seq=k, stamp_ns=1, k=k, V=[V, V], u=[0, 0], e=[0, 0, 0],
                         status="ok", step_time_ms=1.0, design_hash="d", run="n1")  # fmt: skip

    c0, c1, other = cmd(0, 0.1), cmd(1, 0.2), cmd(0, 0.9)
    r = RobotLog("r0", states=[state(0, ""), state(1, m.command_digest(c0))], commands=[c0],
                 run="n1")  # fmt: skip
    first = r.applied()
    assert first == {0: c0} and r.applied() is first  # kept
    r.commands += [other, c1]
    r.states.append(state(2, m.command_digest(c1)))
    assert r.applied() == {0: c0, 1: c1} and [c.V[0] for c in r.not_applied()] == [0.9]
    r.max_k = 1  # the bound leaves step 2's state out
    assert r.applied() == {0: c0}
    r.run = "n2"  # another run: none of these states
    assert r.applied() == {}


@pytest.mark.parametrize("steps", [0, 1])
def test_the_run_view_of_a_robot_with_hardly_any_record(tmp_path, steps):
    """A robot whose record holds no step at all (its last state only) or one: its run view
    is empty (or one row) with consistent shapes, and every figure of the report is still
    drawn or says why."""
    from tubempc.kinds.robot import figures as rf
    from tubempc.kinds.robot.recording import robot_run
    from tubempc.wire.recording import RecordingWriter

    path = tmp_path / "few.mcap"
    if steps:
        run = _fleet_recording(path, ["r0"], worst="r0", steps=steps)
    else:
        from tubempc.scenario import load_scenario

        with RecordingWriter(path) as w:
            info = m.RunInfo(seq=0, stamp_ns=1, scenario=load_scenario("smoke").to_dict(),
                             robots=("r0",), clock="lockstep")  # fmt: skip
            w.write("tubempc/run/info", m.encode(info), 1)
            st = m.State(robot="r0", seq=0, stamp_ns=1, k=0, t=0.0, pose=[0.0, 0.0, 0.0],
                         slip_measured=[0.1, 0.1], V_applied=[0.0, 0.0], status="done")
            w.write("tubempc/r0/state", m.encode(st), 2)  # fmt: skip
        run = load(path)
    view = robot_run(run, "r0")
    T = len(view.t)
    assert T == steps and view.pose.shape == (T + 1, 3) and view.ref_pose.shape == (T + 1, 3)
    assert view.V_req.shape == (T, 2) and view.tightened_x_b.shape[0] == T
    assert len(rf.robot_figures(run)) == len(rf.FIGURES)
