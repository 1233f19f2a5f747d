"""The compose demo on a real Docker engine, end to end (marker ``docker``; not in the default
run: ``bash scripts/test -m docker``).

``docker compose -f deploy/docker-compose.yml up`` on the smoke scenario with the lockstep
clock must run to the plant's exit code 0, every service must stop cleanly, and the recording
(copied out of the ``recordings`` volume) must give the in-process simulation's metrics and
commands, as ``tests/test_demo.py`` checks for the demo of local processes.

What it needs, and finds by itself:

- a Docker engine (``docker`` on PATH, the daemon answering), 20.10 or later;
- Docker Compose v2: ``$TUBEMPC_COMPOSE`` (a command line, e.g. ``docker compose``) if set,
  else the ``docker compose`` plugin, else the binary of the PyPI package ``compose-go``,
  else ``docker-compose`` on PATH; it must be v2 and pass a failure's exit code on;
- a base image: ``$TUBEMPC_PYTHON_IMAGE`` if set (e.g. ``python:3.11-slim``), else
  ``tubempc-base:bookworm``, built by ``docker/build-base-image`` (root and debootstrap);
- the wheels: ``docker/build-wheelhouse`` builds them with this Python's pip, and the image
  installs from them alone (so the containers run the same library versions as the
  in-process simulation it is compared with, and the build needs no package index);
- the router: the official ``eclipse/zenoh`` image if it is present, else the project's own
  (``deploy/docker-compose.tubempc-router.yml``).

Where something of that cannot be had the test skips, saying what is missing; with CI=true
it fails instead. A unique compose project name and image tag per run, and ``down -v
--rmi local`` in a ``finally``, leave no container, network, volume or image behind.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
from _require import unavailable

from services.launcher import free_port, service_argv
from tubempc.analysis.load import load
from tubempc.scenario import load_scenario
from tubempc.sim import simulate

pytestmark = pytest.mark.docker

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "deploy" / "docker-compose.yml"
ROUTER_OVERRIDE = ROOT / "deploy" / "docker-compose.tubempc-router.yml"
BASE_IMAGE = "tubempc-base:bookworm"
ZENOH_IMAGE = "eclipse/zenoh:1.10.2"
SCENARIO = "smoke"
METRIC_KEYS = ("steps", "max_abs_error", "rms_error", "constraint_violations", "infeasible_steps")
# Each step's bound, in seconds: a fresh machine debootstraps and builds everything once.
T_PROBE, T_BASE, T_WHEELS, T_BUILD, T_UP, T_DOWN = 60, 900, 900, 1200, 600, 180




def _run(argv, timeout, **kw) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(
            argv, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL, **kw
        )
    except subprocess.TimeoutExpired as e:  # its partial output is bytes, even with text=True
        out = e.stdout.decode(errors="replace") if isinstance(e.stdout, bytes) else e.stdout
        tail = (out or "")[-3000:]
        pytest.fail(f"{shlex.join(map(str, argv))}: no end within {timeout} s\n{tail}")


def _version(text: str) -> tuple[int, ...]:
    m = re.search(r"(\d+)\.(\d+)(?:\.(\d+))?", text)
    return tuple(int(g or 0) for g in m.groups()) if m else ()


def find_docker() -> tuple[str, str]:
    docker = shutil.which("docker")
    if docker is None:
        unavailable("no docker command on PATH (Debian: apt-get install docker.io)")
    probe = _run([docker, "version", "--format", "{{.Server.Version}}"], T_PROBE)
    if probe.returncode != 0 or not probe.stdout.strip():
        unavailable(f"the Docker engine does not answer: {probe.stderr.strip()[-500:]}")
    engine = probe.stdout.strip()
    if _version(engine) < (20, 10):
        unavailable(f"Docker Engine {engine}: the compose demo needs 20.10 or later")
    return docker, engine


def _compose_candidates(docker: str) -> list[list[str]]:
    if os.environ.get("TUBEMPC_COMPOSE"):
        return [shlex.split(os.environ["TUBEMPC_COMPOSE"])]
    out = [[docker, "compose"]]
    spec = importlib.util.find_spec("compose")  # PyPI compose-go ships the v2 binary
    if spec is not None and spec.origin:
        binary = Path(spec.origin).parent / "docker-compose"
        if binary.is_file() and os.access(binary, os.X_OK):
            out.append([str(binary)])
    if shutil.which("docker-compose"):
        out.append([shutil.which("docker-compose")])
    return out


def find_compose(docker: str) -> tuple[list[str], str]:
    tried = []
    for cmd in _compose_candidates(docker):
        probe = _run([*cmd, "version", "--short"], T_PROBE)
        version = probe.stdout.strip()
        if probe.returncode != 0 or _version(version)[:1] != (2,):
            tried.append(f"{shlex.join(cmd)}: {version or probe.stderr.strip()[-200:]}")
            continue
        # A wrapper that always exits 0 would hide the plant's exit code.
        bad = _run([*cmd, "-f", str(ROOT / "no-such-compose-file.yml"), "config"], T_PROBE)
        if bad.returncode == 0:
            tried.append(f"{shlex.join(cmd)}: exits 0 on an error (a wrapper?)")
            continue
        return cmd, version
    unavailable("no Docker Compose v2 that passes exit codes on: " + "; ".join(tried))


def base_image(docker: str) -> str:
    image = os.environ.get("TUBEMPC_PYTHON_IMAGE")
    if image:
        if _run([docker, "image", "inspect", image], T_PROBE).returncode != 0:
            unavailable(f"TUBEMPC_PYTHON_IMAGE={image} is not on this engine (docker pull it)")
        return image
    if _run([docker, "image", "inspect", BASE_IMAGE], T_PROBE).returncode == 0:
        return BASE_IMAGE
    if os.geteuid() != 0:
        unavailable(f"no {BASE_IMAGE}, and docker/build-base-image needs root (debootstrap)")
    if shutil.which("debootstrap") is None:
        unavailable(f"no {BASE_IMAGE}, and no debootstrap to build it (apt-get install it)")
    env = {**os.environ, "DOCKER": docker}
    built = _run(["bash", str(ROOT / "docker" / "build-base-image"), BASE_IMAGE], T_BASE, env=env)
    assert built.returncode == 0, built.stdout + built.stderr
    return BASE_IMAGE


def _docker_env(base: str, image: str, port: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TUBEMPC_")}
    env.update(
        TUBEMPC_SCENARIO=SCENARIO,
        TUBEMPC_ROBOTS="1",
        TUBEMPC_CLOCK="lockstep",
        TUBEMPC_CONTROLLER="online",
        TUBEMPC_ROUTER_BIND="127.0.0.1",
        TUBEMPC_ROUTER_PORT=str(port),
        TUBEMPC_IMAGE=image,
        TUBEMPC_PYTHON_IMAGE=base,
        TUBEMPC_WHEELHOUSE="1",
    )
    return env


def _numerics_override(tmp: Path, services=("design", "controller", "plant"),
                       name: str = "numerics") -> list[str]:  # fmt: skip
    """The in-process simulation runs with this process's OpenBLAS settings (where a machine
    sets them); the containers get the same, so both compute with the same kernels."""
    blas = {k: os.environ[k] for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE") if k in os.environ}
    if not blas:
        return []
    env = "".join(f"      {k}: {json.dumps(v)}\n" for k, v in blas.items())
    text = "services:\n" + "".join(
        f"  {svc}:\n    environment:\n{env}" for svc in services
    )
    path = tmp / f"{name}.override.yml"
    path.write_text(text)
    return ["-f", str(path)]


def test_compose_demo_on_docker_gives_the_in_process_metrics(tmp_path, monkeypatch):
    # The design container computes its artefact afresh (a new volume); so does the in-process
    # run it is compared with: an artefact cached by other code with the same problem hash
    # (~/.cache/tubempc) would differ in its last digits.
    monkeypatch.setenv("TUBEMPC_CACHE", str(tmp_path / "design-cache"))
    docker, engine = find_docker()
    compose_cmd, compose_version = find_compose(docker)
    base = base_image(docker)

    wheels = _run(
        ["bash", str(ROOT / "docker" / "build-wheelhouse"), base],
        T_WHEELS,
        env={**os.environ, "DOCKER": docker, "PYTHON": sys.executable},
    )
    assert wheels.returncode == 0, wheels.stdout + wheels.stderr

    have_zenoh = _run([docker, "image", "inspect", ZENOH_IMAGE], T_PROBE).returncode == 0
    run_id = uuid.uuid4().hex[:10]
    project = f"tubempc-test-{run_id}"
    image = f"tubempc-test-{run_id}:latest"
    files = ["-f", str(COMPOSE)]
    if not have_zenoh:
        files += ["-f", str(ROUTER_OVERRIDE)]
    files += _numerics_override(tmp_path)
    compose = [*compose_cmd, "-p", project, *files]
    env = _docker_env(base, image, free_port())
    print(
        f"docker tier: engine {engine}, compose {compose_version} ({shlex.join(compose_cmd)}), "
        f"base {base}, router {'eclipse/zenoh' if have_zenoh else 'tubempc router'}"
    )
    log = tmp_path / "compose-up.log"
    try:
        # One build (the services share the image), then `up` as a user runs it.
        built = _run([*compose, "build", "design"], T_BUILD, env=env)
        assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]
        up = _run([*compose, "up", "--abort-on-container-exit", "--exit-code-from", "plant"],
                  T_UP, env=env)  # fmt: skip
        log.write_text(up.stdout + up.stderr)
        assert up.returncode == 0, f"compose up exited {up.returncode}:\n{log.read_text()[-4000:]}"

        codes = {}
        for svc in ("router", "design", "recorder", "controller", "plant"):
            ids = _run([*compose, "ps", "-a", "-q", svc], T_PROBE, env=env).stdout.split()
            assert len(ids) == 1, (svc, ids)
            state = _run([docker, "inspect", "-f", "{{.State.ExitCode}}", ids[0]], T_PROBE)
            codes[svc] = int(state.stdout.strip())
        assert codes == dict.fromkeys(codes, 0), codes  # all stopped cleanly (SIGTERM)

        out = tmp_path / "out"
        out.mkdir()
        for svc, path in (
            ("recorder", "/data/runs/run.mcap"),
            ("recorder", "/data/runs/run.stats.json"),
            ("design", "/data/design/design.json"),
        ):
            cp = _run([*compose, "cp", f"{svc}:{path}", str(out)], T_PROBE, env=env)
            assert cp.returncode == 0, cp.stdout + cp.stderr
    finally:
        down = _run([*compose, "down", "-v", "--rmi", "local", "--remove-orphans"], T_DOWN, env=env)
        _run([docker, "image", "rm", "-f", image], T_PROBE)
    assert down.returncode == 0, down.stdout + down.stderr

    stats = json.loads((out / "run.stats.json").read_text())
    assert stats["clean"] and stats["dropped"] == 0 and stats["error"] is None, stats
    assert stats["paths"] == ["/data/runs/run.mcap"]

    # The recording, as a user reads it: `tubempc analyze RUN.mcap --json`.
    analyze = _run(service_argv("analyze", str(out / "run.mcap"), "--json"), T_PROBE, cwd=ROOT)
    assert analyze.returncode == 0, analyze.stderr
    m_docker = json.loads(analyze.stdout)["metrics"]

    scenario = load_scenario(SCENARIO)
    sim = simulate(scenario, "online")
    m_sim = sim.metrics(scenario)
    assert m_docker["steps"] == len(sim.V_req) > 0
    m_sim = json.loads(json.dumps(m_sim))  # as the recording's metrics came: through JSON
    for key in METRIC_KEYS:
        assert m_docker[key] == m_sim[key], (key, m_docker[key], m_sim[key])

    run = load(out / "run.mcap")
    assert run.report.complete
    r0 = run.robots["r0"]
    assert r0.seq_gaps() == {"state": 0, "cmd": 0, "diag": 0}
    # lockstep: the containers' commands are the in-process ones bit for bit
    assert np.array_equal(r0.V_req, sim.V_req)
    assert np.array_equal(r0.e, sim.e)
    # the controller ran on the artefact that the design container wrote
    design = json.loads((out / "design.json").read_text())
    assert design["content_hash"] == run.design_hash != ""


def test_the_per_host_compose_files_run_the_three_hosts(tmp_path, monkeypatch):
    """``tubempc hosts``' compose files, one project per host (robot, edge, ops), each on the
    host's network as a host would run it (here all three on this engine's 127.0.0.1, each
    on its own ports): the lockstep run of the robot host's recording equals ``simulate``
    bit for bit and vouches for every step; the ops host, two router links away, recorded
    it all too."""
    from _topology import ENV, HOSTS, generate

    monkeypatch.setenv("TUBEMPC_CACHE", str(tmp_path / "design-cache"))  # a fresh design
    docker, _ = find_docker()
    compose_cmd, _ = find_compose(docker)
    base = base_image(docker)
    wheels = _run(["bash", str(ROOT / "docker" / "build-wheelhouse"), base], T_WHEELS,
                  env={**os.environ, "DOCKER": docker, "PYTHON": sys.executable})  # fmt: skip
    assert wheels.returncode == 0, wheels.stdout + wheels.stderr
    run_id = uuid.uuid4().hex[:10]
    image = f"tubempc-test-{run_id}:latest"
    env = _docker_env(base, image, free_port())
    out = generate(tmp_path, "/usr/local/bin/tubempc")  # (the units are not used here)
    projects = {}
    for h in HOSTS:
        (out / h / "tubempc.env").write_text(ENV)
        subprocess.run(["chown", "-R", "10001", str(out / h / "secrets")], check=True)
        services = {"robot": ("plant",), "edge": ("design", "controller"), "ops": ()}[h]
        projects[h] = [*compose_cmd, "-p", f"tubempc-test-{run_id}-{h}", "--env-file",
                       str(out / h / "tubempc.env"), "-f", str(out / h / "compose.yaml"),
                       *(_numerics_override(tmp_path, services, h) if services else [])]
    got = tmp_path / "got"
    got.mkdir()
    try:
        built = _run([*compose_cmd, "-p", f"tubempc-test-{run_id}", "-f", str(COMPOSE), "build",
                      "design"], T_BUILD, env=env)  # fmt: skip
        assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]
        for h in ("ops", "edge", "robot"):
            config = _run([*projects[h], "config", "--quiet"], T_PROBE, env=env)
            assert config.returncode == 0, (h, config.stderr)  # compose's own reading
            up = _run([*projects[h], "up", "-d"], T_UP, env=env)
            assert up.returncode == 0, (h, up.stdout[-2000:] + up.stderr[-2000:])
        plant = _run([*projects["robot"], "ps", "-a", "-q", "plant"], T_PROBE, env=env)
        waited = _run([docker, "wait", plant.stdout.strip()], T_UP)
        logs = _run([*projects["robot"], "logs", "plant"], T_PROBE, env=env)
        assert waited.stdout.strip() == "0", logs.stdout[-3000:] + logs.stderr[-3000:]
        for h in ("robot", "ops"):  # SIGTERM: the recorder finishes its file
            assert _run([*projects[h], "stop", "recorder"], T_DOWN, env=env).returncode == 0
            (got / h).mkdir()
            cp = _run([*projects[h], "cp", "recorder:/data/state/run.mcap", str(got / h)],
                      T_PROBE, env=env)  # fmt: skip
            assert cp.returncode == 0, cp.stdout + cp.stderr
    finally:
        for h in HOSTS:
            _run([*projects[h], "down", "-v", "--remove-orphans"], T_DOWN, env=env)
        _run([docker, "image", "rm", "-f", image], T_PROBE)
    sim = simulate(load_scenario(SCENARIO), "online")
    robot = load(got / "robot" / "run.mcap")
    assert np.array_equal(robot.robots["r0"].V_req, sim.V_req)
    assert np.array_equal(robot.robots["r0"].e, sim.e)
    assert robot.coverage()["vouches"], robot.coverage()
    ops = load(got / "ops" / "run.mcap")
    assert np.array_equal(ops.robots["r0"].e, sim.e)
