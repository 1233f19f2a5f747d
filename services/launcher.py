"""The demo launcher: every service as its own OS process, on an embedded Zenoh router.

``run_demo`` opens a Zenoh session in router mode in this process (the embedded router; or
connects to an external one), starts ``tubempc recorder``, ``tubempc design``,
``tubempc controller`` (one or more) and ``tubempc plant`` as child processes, supervises them
(a service other than the plant that dies is restarted with backoff, and the restart is an
event on the record), waits for the plant to finish the scenario, stops the others with
SIGTERM, and analyses the recording. Everything lands in the output directory.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import bus
from .common import EventLog

__all__ = ["DemoOptions", "run_demo", "summary", "free_port", "service_argv"]


@dataclass
class DemoOptions:
    scenario: str = "challenging"
    seed: int | None = None
    horizon: int | None = None
    robots: int = 1
    controllers: int = 1
    controller: str = "online"
    clock: str = "lockstep"
    speed: float = 1.0
    listen: list = field(default_factory=list)
    connect: str | None = None
    max_steps: int | None = None
    timeout_s: float = 900.0
    out: str = "runs/demo"
    report: bool = True
    restart: bool = True
    extra_plant_args: list = field(default_factory=list)

    @classmethod
    def from_args(cls, a) -> DemoOptions:
        return cls(
            scenario=a.scenario,
            seed=a.seed,
            horizon=a.horizon,
            robots=a.robots,
            controllers=a.controllers,
            controller=a.controller,
            clock=a.clock,
            speed=a.speed,
            listen=list(a.listen),
            connect=a.connect,
            max_steps=a.max_steps,
            timeout_s=a.timeout,
            out=a.out,
            report=not a.no_report,
        )


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_argv(command: str, *args: str) -> list[str]:
    """The command line of a service: ``tubempc COMMAND ...`` (so ``ps`` shows which is which)."""
    exe = Path(sys.executable).with_name("tubempc")
    if exe.exists():
        return [str(exe), command, *args]
    found = shutil.which("tubempc")
    if found:
        return [found, command, *args]
    return [sys.executable, "-m", "services", command, *args]


class _Child:
    """A supervised service process."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, restart: bool):
        self.name, self.argv, self.restart = name, argv, restart
        self.log_path = log_dir / f"{name}.log"
        self.restarts = 0
        self.proc: subprocess.Popen | None = None
        self.next_start = 0.0
        self.start()

    def start(self) -> None:
        log = open(self.log_path, "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            self.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
        )
        log.close()

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def stop(self, timeout_s: float = 15.0) -> int | None:
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(5)


def run_demo(opt: DemoOptions) -> dict:
    """Run the distributed demo; returns the result dict (``recording``, ``metrics``, ...)."""
    out = Path(opt.out)
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    recording = out / "run.mcap"
    for stale in (recording, out / "run.stats.json"):
        if stale.exists():
            stale.unlink()
    artefact = out / "design.json"
    if opt.connect:
        endpoint = opt.connect
        router_conf = None
    else:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router_conf = bus.make_config("router", listen=[endpoint, *opt.listen])
    common = ["--connect", endpoint, "--scenario", opt.scenario]
    if opt.seed is not None:
        common += ["--seed", str(opt.seed)]
    if opt.horizon is not None:
        common += ["--horizon", str(opt.horizon)]
    result: dict = {
        "ok": False,
        "recording": str(recording),
        "artefact": str(artefact),
        "endpoint": endpoint,
        "services": {},
    }
    t0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        if router_conf is not None:
            stack.enter_context(bus.open_session(router_conf))  # the embedded router
        session = stack.enter_context(
            bus.open_session(bus.make_config("client", connect=[endpoint]))
        )
        if True:
            log = EventLog(session, "launcher")
            children: dict[str, _Child] = {}
            children["recorder"] = _Child(
                "recorder",
                service_argv("recorder", "--connect", endpoint, "--out", str(recording)),
                logs,
                opt.restart,
            )
            children["design"] = _Child(
                "design",
                service_argv("design", *common, "--out", str(artefact)),
                logs,
                opt.restart,
            )
            ctrl_names = []
            for i in range(opt.controllers):
                name = "controller" if opt.controllers == 1 else f"controller{i}"
                args = [
                    *common,
                    "--controller",
                    opt.controller,
                    "--name",
                    name,
                    "--artefact",
                    str(artefact),
                ]
                if opt.controllers > 1:  # share the fleet round robin
                    mine = [f"r{j}" for j in range(i, opt.robots, opt.controllers)]
                    args += ["--robots", ",".join(mine)]
                children[name] = _Child(name, service_argv("controller", *args), logs, opt.restart)
                ctrl_names.append(name)
            plant_args = [
                *common,
                "--robots",
                str(opt.robots),
                "--clock",
                opt.clock,
                "--speed",
                str(opt.speed),
                "--require",
                ",".join([*ctrl_names, "recorder", "designer"]),
                *opt.extra_plant_args,
            ]
            if opt.max_steps is not None:
                plant_args += ["--max-steps", str(opt.max_steps)]
            children["plant"] = _Child("plant", service_argv("plant", *plant_args), logs, False)
            log("started", json.dumps({k: c.argv for k, c in children.items()}))
            plant = children["plant"]
            while plant.poll() is None:
                if time.monotonic() - t0 > opt.timeout_s:
                    log("error", f"timeout after {opt.timeout_s} s")
                    result["error"] = f"timeout after {opt.timeout_s} s"
                    plant.stop()
                    break
                for name, c in children.items():
                    if name == "plant" or not c.restart or c.poll() is None:
                        continue
                    now = time.monotonic()
                    if c.next_start == 0.0:
                        c.next_start = now + min(8.0, 0.5 * 2**c.restarts)
                        log("service_died", f"{name} exited with {c.poll()}")
                    elif now >= c.next_start:
                        c.restarts += 1
                        c.next_start = 0.0
                        log("restart", f"{name} restart #{c.restarts}")
                        c.start()
                time.sleep(0.1)
            result["services"]["plant"] = {"exit": plant.poll()}
            # the plant published "done"; give the recorder a moment to receive everything
            time.sleep(0.3)
            for name in [*ctrl_names, "design", "recorder"]:
                code = children[name].stop()
                result["services"][name] = {"exit": code, "restarts": children[name].restarts}
            log("stopped", json.dumps(result["services"]))
    result["wall_time_s"] = time.monotonic() - t0
    stats_file = out / "run.stats.json"
    if stats_file.exists():
        result["recorder"] = json.loads(stats_file.read_text())
    if recording.exists():
        from tubempc.analysis.load import load

        run = load(recording)
        result["metrics"] = run.metrics() if run.scenario is not None else {}
        result["recording_complete"] = run.report.complete
        (out / "metrics.json").write_text(json.dumps(result["metrics"], indent=2))
        if opt.report:
            result["figures"] = _figures(run, out)
        plant_ok = result["services"]["plant"]["exit"] == 0
        result["ok"] = bool(plant_ok and run.report.complete and "error" not in result)
    else:
        result["error"] = result.get("error", "no recording was written")
    (out / "demo.json").write_text(json.dumps(result, indent=2))
    return result


def _figures(run, out: Path) -> list[str]:
    try:
        from tubempc.analysis import report
    except ImportError:
        return []
    try:
        return [str(p) for p in report.figures(run, out)]
    except Exception as e:  # noqa: BLE001 - a figure must not lose the run's results
        return [f"figures failed: {type(e).__name__}: {e}"]


def summary(result: dict) -> str:
    lines = [f"recording: {result['recording']}", f"artefact:  {result['artefact']}"]
    met = result.get("metrics") or {}
    robots = met.get("robots", {"r0": met} if met else {})
    for r, mm in robots.items():
        mx = mm["max_abs_error"]
        lines.append(
            f"{r}: {mm['controller']} N={mm['horizon']} {mm['steps']} steps, max |e| "
            f"{mx['longitudinal_m']:.4f} m {mx['lateral_m']:.4f} m {mx['orientation_deg']:.3f}°, "
            f"violations {mm['constraint_violations']['any']}, infeasible "
            f"{mm['infeasible_steps']}"
        )
    if "error" in result:
        lines.append(f"error: {result['error']}")
    lines.append("ok" if result.get("ok") else "FAILED")
    return "\n".join(lines)
