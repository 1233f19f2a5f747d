"""A fleet controller that serves every robot's states (``tubempc/*/state``, no ``--robots``:
the compose default) answers every state of every tick: 100 lockstep runs of 6 robots, one
after the other, through a router process, against one controller process (each run a new
announcement; the controller starts each run's robots afresh)."""

from __future__ import annotations

import subprocess
import threading

import pytest

from services import bus
from services import plant as plant_service
from services.design import compute_once
from services.launcher import free_port, service_argv
from tubempc.scenario import load_scenario

pytestmark = [pytest.mark.network, pytest.mark.slow]

RUNS, ROBOTS, STEPS = 100, 6, 12


def test_every_state_of_every_tick_is_answered(tmp_path):
    sc = load_scenario("smoke")
    artefact = tmp_path / "design.json"
    compute_once(sc, artefact)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    logs = tmp_path / "logs"
    logs.mkdir()
    router = subprocess.Popen(
        service_argv("router", "--listen", endpoint, "--log-level", "warn"),
        stdout=subprocess.DEVNULL, stderr=open(logs / "router.log", "w"),
    )  # fmt: skip
    controller = subprocess.Popen(
        service_argv("controller", "--connect", endpoint, "--mode", "client", "--scenario",
                     "smoke", "--artefact", str(artefact)),
        stdout=open(logs / "controller.log", "w"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    missed = []
    try:
        for run in range(RUNS):
            stats = plant_service.main(
                bus.make_config("client", connect=[endpoint]),
                sc,
                robots=ROBOTS,
                clock="lockstep",
                # a state left unanswered waits out this timeout (then a safe stop): short, so
                # that a miss costs 2 s, not the test's time
                step_timeout_s=2.0,
                max_steps=STEPS,
                wait_peers_s=60.0,
                stop_event=threading.Event(),
            )
            if stats.safe_stops or stats.commands_applied != ROBOTS * STEPS:
                missed.append((run, stats.safe_stops, stats.per_robot_safe_stops))
            assert controller.poll() is None, (logs / "controller.log").read_text()[-2000:]
    finally:
        for proc in (controller, router):
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
    print(f"{RUNS} runs of {ROBOTS} robots x {STEPS} steps: {len(missed)} with a miss", missed)
    assert missed == [], missed
    log = (logs / "controller.log").read_text()
    stopped = [line for line in log.splitlines() if '"skipped_states"' in line]
    assert stopped, log[-2000:]
    assert '"skipped_states": 0' in stopped[-1], stopped[-1]

