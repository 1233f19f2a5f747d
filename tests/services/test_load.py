"""Load: 100 robots in realtime through the distributed demo, for a bounded time.

Measured from the recording (:mod:`tubempc.analysis.load`): the loop latency (a state's
``stamp_ns`` → the recorder's log time of the command answering it), recorder drops and
sequence gaps; and from ``/proc/<pid>/status`` the resident memory of the controller and
plant processes, sampled over the run (its slope must be ~0: no growth per step)."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import tubempc
from services.launcher import DemoOptions, run_demo
from tubempc.analysis.load import load

pytestmark = [pytest.mark.network, pytest.mark.slow]

ROBOTS = 100
STEPS = 44  # 44 periods of 0.35 s at speed 1: ~15 s of realtime
SPEED = 1.0


def _children_rss_kb() -> dict[str, int]:
    """VmRSS [kB] of this process's children that are a ``tubempc controller|plant``."""
    out = {}
    me = os.getpid()
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid != me:
                continue
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            role = next((a.decode() for a in argv[1:3] if a in (b"controller", b"plant")), None)
            if role is None:
                continue
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    out[f"{role}:{pid}"] = int(line.split()[1])
        except (OSError, ValueError, IndexError):
            continue  # the process went away meanwhile
    return out


def test_100_robots_realtime(tmp_path):
    text = (Path(tubempc.__file__).parent / "scenarios" / "smoke.toml").read_text()
    scen = tmp_path / "load.toml"
    scen.write_text(text.replace("steps = 20", f"steps = {STEPS + 1}"))
    samples: list[tuple[float, dict]] = []
    done = threading.Event()

    def sample():
        while not done.wait(0.25):
            rss = _children_rss_kb()
            if rss:
                samples.append((time.monotonic(), rss))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        result = run_demo(
            DemoOptions(
                scenario=str(scen),
                robots=ROBOTS,
                clock="realtime",
                speed=SPEED,
                out=str(tmp_path / "out"),
                timeout_s=180,
                report=False,
            )
        )
    finally:
        done.set()
        sampler.join(timeout=5)
    assert result["ok"], {k: result.get(k) for k in ("error", "services", "recordings")}
    stats = result["recorder"]
    assert stats["dropped"] == 0 and stats["clean"]
    run = load(result["recording"])
    assert len(run.robots) == ROBOTS
    lat = np.concatenate([r.loop_latency_ms() for r in run.robots.values()])
    answered = sum(len({c.k for c in r.commands}) for r in run.robots.values())
    gaps = {
        kind: sum(r.seq_gaps()[kind] for r in run.robots.values())
        for kind in ("state", "cmd", "diag")
    }
    period_ms = 350.0 / SPEED
    p50, p99, worst = np.percentile(lat, [50, 99, 100])
    # Memory: per process, the RSS slope over the steady part (after the first third).
    t_run = [t for t, _ in samples]
    slopes = {}
    for name in sorted({k for _, d in samples for k in d}):
        pts = [(t, d[name]) for t, d in samples if name in d]
        pts = pts[len(pts) // 3 :]
        if len(pts) >= 8:
            t, kb = np.array(pts, float).T
            slopes[name] = float(np.polyfit(t - t[0], kb / 1024.0, 1)[0] * 60.0)  # MB/min
    figures = {
        "robots": ROBOTS,
        "steps": STEPS,
        "messages_per_s": round(
            stats["received"] / max(1e-9, (stats["stopped_ns"] - stats["started_ns"]) * 1e-9), 1
        ),
        "answered_steps": answered,
        "latency_ms": {"p50": round(p50, 2), "p99": round(p99, 2), "max": round(worst, 2)},
        "recorder_dropped": stats["dropped"],
        "seq_gaps": gaps,
        "rss_slope_MB_per_min": {k: round(v, 2) for k, v in slopes.items()},
        "rss_MB_last": {
            k: round(v / 1024, 1) for k, v in (samples[-1][1] if samples else {}).items()
        },
        "sampled_s": round(t_run[-1] - t_run[0], 1) if t_run else 0,
    }
    lost_states = {(r.robot, k) for r in run.robots.values()
                   for k in set(range(STEPS + 1)) - {s.k for s in r.states}}  # fmt: skip
    unanswered = {(r.robot, k) for r in run.robots.values()
                  for k in set(range(STEPS)) - {c.k for c in r.commands}}  # fmt: skip
    figures["states_missing_in_recording"] = len(lost_states)
    figures["steps_unanswered"] = len(unanswered)
    figures["both"] = len(lost_states & unanswered)
    print("\nload:", json.dumps(figures))
    (tmp_path / "load.json").write_text(json.dumps(figures, indent=2))
    # Every robot was served nearly every step, within the period.
    assert answered >= 0.95 * ROBOTS * STEPS
    assert p99 < period_ms
    # Loss inside Zenoh (DROP) is not a recorder drop: it shows as sequence gaps. Seen at this
    # load in some runs (a few bursts of consecutive robots in one tick, missing at both the
    # controller and the recorder); bounded here, reported always.
    assert gaps["state"] <= 0.01 * ROBOTS * (STEPS + 1)
    assert gaps["cmd"] <= 0.01 * ROBOTS * STEPS and gaps["diag"] <= 0.01 * ROBOTS * STEPS
    assert len(slopes) >= 2
    for name, slope in slopes.items():
        assert slope < 20.0, (name, slope)  # MB/min; steady state is ~0, noise a few MB/min
