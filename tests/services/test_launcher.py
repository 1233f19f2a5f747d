"""The launcher: a run recorded in several parts is analysed whole, SIGTERM stops every
service cleanly, and ``replay --check --artefact`` rejects what is not an artefact file."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services import replay
from services.launcher import DemoOptions, Fault, recording_parts, run_demo, service_argv
from tubempc.analysis.load import load
from tubempc.errors import ArtefactError
from tubempc.scenario import load_scenario
from tubempc.wire import keys
from tubempc.wire import messages as m
from tubempc.wire import recording as rec
from tubempc.wire.recording import RecordingWriter

# ------------------------------------------------------------------------ synthetic parts


def _write_part(path: Path, ks, *, t0: int, run_info: bool = False) -> Path:
    """A recording part holding the states and commands of robot r0 for the steps ``ks``."""
    scenario = load_scenario("smoke")
    with RecordingWriter(path) as w:
        if run_info:
            info = m.RunInfo(seq=0, stamp_ns=t0, scenario=scenario.to_dict(), robots=("r0",),
                             clock="lockstep")  # fmt: skip
            w.write(keys.RUN_INFO, m.encode(info), t0)
            started = m.Event(seq=0, stamp_ns=t0, service="controller", kind="started",
                              text=json.dumps({"controller": "online", "horizon": 3}))  # fmt: skip
            w.write(keys.events("controller"), m.encode(started), t0)
        for k in ks:
            stamp = t0 + (k + 1) * 10**6
            st = m.State(robot="r0", seq=k, stamp_ns=stamp, k=k, t=0.35 * k,
                         pose=[0.01 * k, 0.0, 0.0], slip_measured=[0.1, 0.1],
                         V_applied=[0.5, 0.5], status="ok")  # fmt: skip
            w.write(keys.state("r0"), m.encode(st), stamp + 1000)
            cmd = m.Command(robot="r0", seq=k, stamp_ns=stamp + 2000, k=k, V=[0.6, 0.6],
                            u=[0.0, 0.0], e=[0.001 * k, 0.0, 0.0], status="ok",
                            step_time_ms=0.5, design_hash="")  # fmt: skip
            w.write(keys.cmd("r0"), m.encode(cmd), stamp + 3000)
    return path


def _cut(path: Path, n_bytes: int = 20) -> Path:
    """``path`` without its last ``n_bytes`` (a writer killed before it finished)."""
    data = path.read_bytes()
    path.write_bytes(data[:-n_bytes])
    return path


def test_load_merges_the_parts_of_one_run(tmp_path):
    t0 = time.time_ns()
    first = _cut(_write_part(tmp_path / "run.mcap", range(0, 3), t0=t0, run_info=True))
    second = _write_part(tmp_path / "run-0001.mcap", range(5, 9), t0=t0 + 10**8)
    assert not rec.scan(first).complete and rec.scan(second).complete
    run = load([first, second])
    assert list(run.robots["r0"].k) == [0, 1, 2, 5, 6, 7, 8]  # both parts, in order
    assert run.metrics()["steps"] == 7 > load(first).metrics()["steps"]
    assert run.scenario is not None and run.controller == "online"
    rep = run.report
    assert [r.path for r in rep.parts] == [str(first), str(second)]
    assert rep.messages == rec.scan(first).messages + rec.scan(second).messages
    # the earlier part cut short by a killed recorder is expected: the run is complete
    assert rep.complete and rep.error is None and not rep.all_parts_complete
    assert rep.incomplete_parts == [str(first)]
    assert len(run.summary()["recording"]["parts"]) == 2
    json.dumps(rep.to_dict())
    # a cut last part is not
    cut_last = load([second, _cut(_write_part(tmp_path / "c.mcap", [9], t0=t0 + 10**9))])
    assert not cut_last.report.complete and "c.mcap" in cut_last.report.error


def test_load_of_one_path_is_that_file(tmp_path):
    path = _write_part(tmp_path / "run.mcap", range(4), t0=time.time_ns(), run_info=True)
    one, listed = load(path), load([path])
    assert one.metrics() == listed.metrics()
    scanned = rec.scan(path)
    assert one.report.complete and one.report.messages == scanned.messages
    assert one.report.parts[0].messages == scanned.messages and len(one.report.parts) == 1
    assert one.report.summary() == scanned.summary()
    assert "parts" not in one.summary()["recording"]


# ------------------------------------------------------------------------ replay --artefact


@pytest.fixture
def synthetic_run(tmp_path):
    return _write_part(tmp_path / "run.mcap", range(4), t0=time.time_ns(), run_info=True)


@pytest.mark.parametrize("which", ["directory", "missing", "garbage"])
def test_replay_check_rejects_an_artefact_that_is_not_an_artefact_file(
    synthetic_run, tmp_path, which
):
    bad = {
        "directory": tmp_path / "adir",
        "missing": tmp_path / "nope.json",
        "garbage": tmp_path / "garbage.json",
    }[which]
    if which == "directory":
        bad.mkdir()
    elif which == "garbage":
        bad.write_text("{not json")
    with pytest.raises(ArtefactError):
        replay.check(synthetic_run, artefact=str(bad))
    out = subprocess.run(
        [sys.executable, "-m", "services", "replay", str(synthetic_run), "--check",
         "--artefact", str(bad)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 1, (out.stdout, out.stderr)
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "artefact" in lines[0], out.stderr


# ------------------------------------------------------------------------ recorder restart


@pytest.mark.network
@pytest.mark.slow  # one of the longest end-to-end runs: the slow tier
def test_demo_metrics_cover_every_part_after_a_recorder_restart(tmp_path):
    """SIGKILL the recorder early: the restarted recorder writes ``run-0001.mcap`` and the
    demo's metrics count every plant state in any part (those published while no recorder
    ran are lost), not just the first part's."""
    result = run_demo(
        DemoOptions(
            scenario="smoke",
            clock="realtime",
            out=str(tmp_path / "out"),
            timeout_s=120,
            report=False,
            faults=[Fault(0.8, "recorder", "SIGKILL")],
            restart_backoff_s=0.2,
            extra_args={"recorder": ["--flush-interval", "0.2"]},
        )
    )
    assert result["ok"], result
    parts = recording_parts(result["recording"])
    assert [p.name for p in parts] == ["run.mcap", "run-0001.mcap"]
    per_part = [
        {s.k for s in load(p).robots.get("r0", _NoRobot()).states if s.status != "done"}
        for p in parts
    ]
    every = set().union(*per_part)
    assert result["metrics"]["steps"] == len(every) > len(per_part[0])
    assert 0 < len(per_part[1]) and result["metrics"]["steps"] <= 19
    assert result["recording_parts"] == 2 and result["recording_complete"] is True
    assert [r["complete"] for r in result["recordings"]] == [False, True]
    assert result["incomplete_parts"] == [str(parts[0])]
    assert json.loads((tmp_path / "out" / "metrics.json").read_text()) == result["metrics"]
    assert load(parts).metrics() == result["metrics"]
    # the restarted recorder asked the plant for the run's announcement: its part alone
    # says what ran (issue 23, finding 7)
    second = load(parts[1])
    assert second.run_info is not None and second.run_info.run == load(parts[0]).run_info.run


class _NoRobot:
    commands: list = []
    states: list = []


# ------------------------------------------------------------------------ SIGTERM


def _proc_table() -> dict[int, tuple[int, str, str]]:
    """pid → (parent pid, state, command line) of every process visible in /proc."""
    table = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        table[int(entry.name)] = (int(fields[1]), fields[0], cmdline)
    return table


def _descendants(pid: int) -> set[int]:
    table = _proc_table()
    out, todo = set(), [pid]
    while todo:
        parent = todo.pop()
        for p, (ppid, _state, _cmd) in table.items():
            if ppid == parent and p not in out:
                out.add(p)
                todo.append(p)
    return out


def _alive(table, pids=None, text=None) -> list[str]:
    return [
        f"{p}: {cmd}"
        for p, (_ppid, state, cmd) in table.items()
        if state != "Z" and ((pids is not None and p in pids) or (text and text in cmd))
    ]


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_sigterm_to_the_launcher_stops_every_service_and_finishes_the_recording(tmp_path):
    out = tmp_path / "sigterm-demo"
    argv = service_argv(
        "demo", "--scenario", "smoke", "--clock", "realtime", "--speed", "0.2",
        "--out", str(out), "--no-report", "--timeout", "120",
    )  # fmt: skip
    launcher = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL
    )
    services: set[int] = set()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and launcher.poll() is None:
            services |= _descendants(launcher.pid)
            table = _proc_table()
            plant_up = any(" plant " in table.get(p, (0, "", ""))[2] for p in services)
            if plant_up and (out / "run.mcap").exists():
                break
            time.sleep(0.2)
        assert launcher.poll() is None, launcher.communicate()
        assert plant_up, "the plant did not start within 60 s"
        time.sleep(2.0)  # a few steps on the record
        services |= _descendants(launcher.pid)
        assert len(services) >= 4  # recorder, design, controller, plant
        launcher.send_signal(signal.SIGTERM)
        stdout, stderr = launcher.communicate(timeout=90)
        assert launcher.returncode == 1, (stdout, stderr)
        time.sleep(0.5)
        table = _proc_table()
        assert not _alive(table, pids=services), _alive(table, pids=services)
        assert not _alive(table, text=str(out)), _alive(table, text=str(out))
        result = json.loads((out / "demo.json").read_text())
        assert result["ok"] is False and result["error"] == "stopped by signal"
        parts = recording_parts(out / "run.mcap")
        assert parts and all(rec.scan(p).complete for p in parts)
        assert result["recording_complete"] is True
        assert len(load(parts).robots["r0"].states) > 0
    finally:  # never leave a service of this test running, even when it fails
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(10)
        for pid in services:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                if _proc_table().get(pid, (0, "Z", ""))[1] != "Z":
                    os.kill(pid, signal.SIGKILL)


class _FakeProc:
    def __init__(self, pid):
        self.pid, self.killed = pid, False

    def poll(self):
        return -9 if self.killed else None

    def kill(self):
        self.killed = True


def _fake_child(name, alive_since, lost_at):
    import types

    c = types.SimpleNamespace(name=name, token=name, seen_alive=True, alive_since=alive_since,
                              lost_at=lost_at, ending=False, proc=_FakeProc(len(name)))  # fmt: skip
    c.poll = c.proc.poll
    return c


@pytest.mark.parametrize(
    "present, a_since, a_lost, killed",
    [
        ({"a"}, 1.0, None, True),  # a stayed declared since before b went away: b is hung
        (set(), 1.0, None, False),  # the query sees nobody: this launcher is cut off
        ({"a"}, 3.0, None, False),  # a came back after b went away: everyone went together
        ({"a", "b"}, 1.0, None, False),  # b is back
        ({"a"}, 1.0, 2.0, False),  # a is back from the same loss: no witness (router restart)
    ],
)
def test_hung_service_is_killed_only_when_another_stayed_alive(monkeypatch, present, a_since,
                                                                 a_lost, killed):  # fmt: skip

    from services.launcher import supervision

    monkeypatch.setattr(supervision.bus, "alive_services", lambda session: set(present))
    a, b = _fake_child("a", a_since, a_lost), _fake_child("b", 0.5, 2.0)
    result, events = {}, []
    supervision._kill_hung(None, {"a": a, "b": b}, supervision._heard(), 1.0, 3.5,
                        lambda kind, text: events.append(kind), result)  # fmt: skip
    assert b.proc.killed is killed and not a.proc.killed
    assert (result.get("hung") == [{"service": "b", "pid": 1, "lost_s": 1.5}]) is killed
    assert events == (["service_hung"] if killed else [])
    if not killed and "b" in present:
        assert b.lost_at is None and b.alive_since == 3.5  # back: continuity unknown from now
    elif not killed:
        assert b.lost_at == 3.5 + supervision.REJOIN_S  # time to reconnect, then look again
    if a_lost is not None:
        assert a.lost_at is None and a.alive_since == 3.5


def test_a_service_that_announced_its_end_is_not_killed(monkeypatch):

    from services.launcher import supervision

    monkeypatch.setattr(supervision.bus, "alive_services", lambda session: pytest.fail("no query"))
    a, b = _fake_child("a", 1.0, None), _fake_child("b", 0.5, 2.0)
    b.ending = True  # b (the plant) said "finished": its token goes on purpose
    supervision._kill_hung(None, {"a": a, "b": b}, supervision._heard(), 1.0, 3.5,
                        lambda *_: None, {})  # fmt: skip
    assert not b.proc.killed


def test_a_failing_liveliness_query_is_logged_not_raised(monkeypatch):

    from services.launcher import supervision

    def boom(session):
        raise RuntimeError("no router")

    monkeypatch.setattr(supervision.bus, "alive_services", boom)
    a, b = _fake_child("a", 1.0, None), _fake_child("b", 0.5, 2.0)
    events = []
    supervision._kill_hung(None, {"a": a, "b": b}, supervision._heard(), 1.0, 3.5,
                        lambda kind, text: events.append((kind, text)), {})  # fmt: skip
    assert not b.proc.killed and events[0][0] == "error" and "no router" in events[0][1]


def test_liveliness_events_mark_the_children(monkeypatch):

    from services.launcher import supervision

    monkeypatch.setattr(supervision.bus, "alive_services", lambda session: pytest.fail("no query"))
    a = _fake_child("a", 0.0, None)
    a.seen_alive = False
    q = supervision._heard()
    for svc, alive, t in [("a", False, 0.5), ("a", True, 1.0), ("x", False, 1.1),
                          ("a", False, 2.0)]:  # fmt: skip
        q.note(svc, b"\x01" if alive else b"", int(t * 1e9))
    supervision._kill_hung(None, {"a": a}, q, 5.0, 2.5, lambda *_: None, {})
    # a loss before the first sighting is ignored; the later loss is noted, not yet acted on
    assert a.seen_alive and a.alive_since == 1.0 and a.lost_at == 2.0 and not a.proc.killed


def test_a_flood_of_tokens_and_beats_is_bounded_and_the_services_still_heard(monkeypatch):
    """Any peer with the run's credentials may declare tokens and publish heartbeats on
    made-up names, or on a service's own: the launcher keeps a bounded number of them, and
    what its own services say between two looks still arrives."""
    from services.launcher import supervision

    monkeypatch.setattr(supervision.bus, "alive_services", lambda session: pytest.fail("no query"))
    a = _fake_child("a", 0.0, None)
    a.seen_alive, a.last_beat = False, None
    tokens, beats = supervision._heard(), supervision._heard()
    tokens.note("a", b"\x01", 1_000_000_000)
    beats.note("a", b"", 1_000_000_000)
    for i in range(20_000):  # made-up names, then one name of its own, flooded
        tokens.note(f"x{i}", b"", 1_100_000_000)
        beats.note(f"x{i}", b"", 1_100_000_000)
    for _ in range(20_000):
        tokens.note("x0", b"\x01", 1_200_000_000)
        beats.note("a", b"", 1_200_000_000)
    for q in (tokens, beats):
        assert q.queue.qsize() <= supervision.HEARD_MAX
        assert q.dropped >= 40_000 - supervision.HEARD_MAX
    tokens.note("a", b"", 2_000_000_000)  # its token goes away: heard despite the flood
    supervision._kill_hung(None, {"a": a}, tokens, 5.0, 2.5, lambda *_: None, {})
    assert a.seen_alive and a.alive_since == 1.0 and a.lost_at == 2.0
    supervision._kill_stuck({"a": a}, beats, 5.0, 2.5, lambda *_: None, {})
    assert a.last_beat == 1.2 and tokens.queue.qsize() == beats.queue.qsize() == 0


def test_its_own_services_are_heard_after_a_flood_of_made_up_names(tmp_path):
    """Found by an adversarial run: 300 beats on made-up names before the services spoke
    filled the names the launcher keeps, and a stuck controller went unnoticed. The names
    of its own children are kept whatever came first."""
    from types import SimpleNamespace

    from services.launcher import supervision

    sup = supervision._Supervisor(SimpleNamespace(restart_backoff_s=0.1),
                                  SimpleNamespace(logs=tmp_path), {})  # fmt: skip
    for i in range(2 * supervision.HEARD_KEYS_MAX):
        sup.beats.note(f"zz{i}", b"", 1)
        sup.liveliness.note(f"zz{i}", b"\x01", 1)
    assert not sup.beats.note("controller", b"", 2)  # a name it does not know: out
    sup.child("controller", ["true"], restart=True)
    assert sup.beats.note("controller", b"", 3) and sup.liveliness.note("controller", b"", 3)
    assert sup.beats.dropped_new_keys == supervision.HEARD_KEYS_MAX + 1


def test_the_summary_of_a_fleet_is_one_line_naming_the_worst_robots():
    from services.launcher import summary
    from tubempc.kinds.robot import SUMMARY_ROBOTS

    def metrics(j):
        return {"controller": "online", "horizon": 3, "steps": 10,
                "max_abs_error": {"longitudinal_m": 0.001 * j, "lateral_m": 0.01 - 0.0001 * j,
                                  "orientation_deg": 0.1},
                "constraint_violations": {"any": int(j == 4)}, "infeasible_steps": 0}  # fmt: skip

    n = SUMMARY_ROBOTS + 1
    result = {"recording": "run.mcap", "artefact": "design.json", "ok": True,
              "metrics": {"robots": {f"r{j}": metrics(j) for j in range(n)}}}  # fmt: skip
    lines = summary(result).splitlines()
    (fleet,) = [ln for ln in lines if "robots:" in ln]
    assert fleet.startswith(f"{n} robots: online N=3, {10 * n} steps")
    assert f"{0.001 * (n - 1):.4f} m (r{n - 1})" in fleet and "0.0100 m (r0)" in fleet
    assert "violations 1" in fleet and lines[-1] == "ok"
    few = dict(result, metrics={"robots": {f"r{j}": metrics(j) for j in (10, 2)}})
    per_robot = [ln.split(":")[0] for ln in summary(few).splitlines()
                 if ln.split(":")[0] in ("r2", "r10")]  # fmt: skip
    assert per_robot == ["r2", "r10"]


def test_the_output_directory_is_this_run_s_own(tmp_path):
    """A previous run is moved aside whole (not deleted, not mixed with the next one's
    files); a directory another user could write, or that is not the user's, is refused."""
    import os

    from services.launcher import fresh_out_dir
    from tubempc.errors import ScenarioError

    out = tmp_path / "demo"
    assert fresh_out_dir(out) is None and out.is_dir()
    assert (out.stat().st_mode & 0o777) == 0o700
    (out / "notes.txt").write_text("mine")  # the user's own file, no run: left as it is
    assert fresh_out_dir(out) is None and (out / "notes.txt").exists()
    (out / "run.mcap").write_bytes(b"an earlier recording")
    (out / "report_tube.png").write_bytes(b"an earlier figure")
    moved = fresh_out_dir(out)
    assert moved is not None and moved.parent == tmp_path and moved.name.startswith("demo.")
    assert (moved / "run.mcap").read_bytes() == b"an earlier recording"
    assert list(out.iterdir()) == []  # nothing of the previous run beside the next one
    (out / "demo.json").write_text("{}")
    again = fresh_out_dir(out)
    assert again != moved and again.exists() and moved.exists()
    os.chmod(out, 0o777)
    with pytest.raises(ScenarioError, match="writable by group or others"):
        fresh_out_dir(out)
    os.chmod(out, 0o700)
    link = tmp_path / "link"
    link.symlink_to(out)
    with pytest.raises(ScenarioError, match="symbolic link"):
        fresh_out_dir(link)
    if os.getuid() == 0:  # (as root: a directory of another uid)
        os.chown(out, 12345, -1)
        with pytest.raises(ScenarioError, match="another user"):
            fresh_out_dir(out)
