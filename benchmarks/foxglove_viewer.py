"""Loop latency of the demo without and with the live Foxglove viewer, in one session.

Runs ``tubempc demo`` (by default lockstep: the plant steps as fast as the loop answers, so the
viewer converts the most messages per second it will see; ``--clock realtime --speed X`` for
the paced loop) in three configurations, interleaved
``--runs`` times so that the load of a shared machine spreads over all of them:

- ``none``: no viewer;
- ``viewer``: ``--foxglove`` with no client (the conversion runs, nothing is sent);
- ``viewer+client``: ``--foxglove`` and a WebSocket client (``foxglove.sdk.v1``) subscribed to
  every channel from before the first step (``--foxglove-wait``), reading every frame.

and reads each recording with ``tubempc analyze --json`` (loop latency: the plant stamping a
state to the recorder receiving its command). Prints one JSON object; 127.0.0.1 only.

    .venv/bin/python benchmarks/foxglove_viewer.py --runs 3 --scenario challenging
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.launcher import free_port, service_argv  # noqa: E402

CASES = ("none", "viewer", "viewer+client")


async def _client(port: int, timeout_s: float) -> dict:
    """Subscribe to every channel and count the frames until the server closes."""
    import websockets

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            url = f"ws://127.0.0.1:{port}"
            ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None)
            break
        except (TimeoutError, OSError, websockets.InvalidHandshake):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    frames = channels = 0
    sub = 1
    try:
        while time.monotonic() < deadline:
            try:
                f = await asyncio.wait_for(ws.recv(), timeout=deadline - time.monotonic())
            except (TimeoutError, websockets.ConnectionClosed):
                break
            if isinstance(f, str):
                msg = json.loads(f)
                if msg.get("op") == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        subs.append({"id": sub, "channelId": ch["id"]})
                        sub += 1
                    channels += len(subs)
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif f[0] == 0x01:
                frames += 1
    finally:
        await ws.close()
    return {"frames": frames, "channels": channels}


def run_case(case: str, scenario: str, robots: int, out: Path, clock: str = "lockstep",
             speed: float = 1.0) -> dict:  # fmt: skip
    args = ["--scenario", scenario, "--robots", str(robots), "--out", str(out), "--no-report",
            "--json", "--timeout", "600", "--clock", clock, "--speed", str(speed)]  # fmt: skip
    port = free_port()
    if case != "none":
        args += ["--foxglove", f"127.0.0.1:{port}"]
    if case == "viewer+client":
        args += ["--foxglove-wait", "60"]
    t0 = time.monotonic()
    demo = subprocess.Popen(service_argv("demo", *args), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    client = None
    try:
        if case == "viewer+client":
            client = asyncio.run(_client(port, 600))
        stdout, stderr = demo.communicate(timeout=900)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait(10)
    wall = time.monotonic() - t0
    if demo.returncode != 0:
        raise RuntimeError(f"{case}: demo failed: {stderr[-2000:]}")
    result = json.loads(stdout)
    analysis = json.loads(subprocess.run(
        service_argv("analyze", str(out / "run.mcap"), "--json"), capture_output=True,
        text=True, check=True, timeout=300).stdout)  # fmt: skip
    per = analysis["per_robot"]
    lat = {r: per[r]["loop_latency_ms"] for r in sorted(per)}
    step = {r: per[r]["compute_time_ms"] for r in sorted(per)}
    return {
        "case": case,
        "wall_s": round(wall, 2),
        "loop_latency_ms": lat,
        "loop_latency_max_step": {r: per[r]["loop_latency_max_step"] for r in sorted(per)},
        "controller_step_ms": step,
        "messages": analysis["recording"].get("messages"),
        "viewer": result.get("foxglove"),
        "client": client,
        "recorder_dropped": (result.get("recorder") or {}).get("dropped"),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--scenario", default="challenging")
    p.add_argument("--robots", type=int, default=1)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--speed", type=float, default=1.0, help="realtime: speed-up factor")
    p.add_argument("--out", help="write the JSON here too")
    a = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.runs):
            for case in CASES:
                out = Path(tmp) / f"{case}-{i}"
                row = run_case(case, a.scenario, a.robots, out, a.clock, a.speed)
                row["run"] = i
                rows.append(row)
                print(json.dumps({k: row[k] for k in ("case", "run", "wall_s",
                                                      "loop_latency_ms")}),
                      file=sys.stderr)  # fmt: skip
    result = {
        "scenario": a.scenario,
        "robots": a.robots,
        "clock": a.clock,
        "speed": a.speed,
        "machine": {"nproc": os.cpu_count(), "python": platform.python_version(),
                    "load_average_start": os.getloadavg()},  # fmt: skip
        "rows": rows,
    }
    text = json.dumps(result, indent=2)
    if a.out:
        Path(a.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
