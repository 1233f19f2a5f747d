"""The demo's recipe (:func:`run_demo`): the run's plan (its kind, agents, controllers,
secrets), the services' command lines, the run itself under supervision
(:mod:`~services.launcher.supervision`), then the recording read back, checked and
reported (figures, the HTML report, the summary). The package's docstring says what the demo
does."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import stat
import time
from pathlib import Path

from tubempc import access, kinds
from tubempc.analysis import report
from tubempc.analysis.load import load
from tubempc.artefact import load as load_artefact
from tubempc.errors import ScenarioError
from tubempc.wire import keys
from tubempc.wire.signing import read_key

from .. import bus
from ..common import run_spec
from ..plant import robot_names
from ..recorder import stats_path_for
from .options import (
    INSECURE_WARNING,
    DemoOptions,
    Fault,
    Plan,
    parse_role_config,
    recording_key,
    run_secrets,
)
from .supervision import (
    _install_stop_handler,
    _stop_children,
    _Supervisor,
    free_port,
    service_argv,
)


def recording_parts(recording: str | Path) -> list[Path]:
    """``run.mcap`` and the parts a restarted recorder continued in (``run-0001.mcap``...),
    in order."""
    recording = Path(recording)
    parts = sorted(recording.parent.glob(f"{recording.stem}-[0-9][0-9][0-9][0-9].mcap"))
    return ([recording] if recording.exists() else []) + parts


def _controller_robots(opt: DemoOptions, spec) -> dict[str, list[str]]:
    """The robots of each controller process of a demo (shared round robin)."""
    c = opt.controllers
    names = ["controller"] if c == 1 else [f"controller{i}" for i in range(c)]
    return {n: robot_names(opt.robots, spec.agent_prefix)[i::c] for i, n in enumerate(names)}


def run_demo(opt: DemoOptions) -> dict:
    """Run the distributed demo; returns the result dict (``recording``, ``metrics``, ...).

    Supervision: a service other than the plant that exits is restarted after a backoff
    (``restart_backoff_s`` doubling per restart, at most 8 s), with ``service_died`` and
    ``restart`` Events. A service that hangs — its process runs, its liveliness token has been
    gone for ``hung_after_s`` (0: never) — is killed first (a ``service_hung`` Event, listed in
    ``result["hung"]``); a hung plant ends the run. ``router="process"`` runs the router as a
    supervised ``tubempc router`` child instead of in this process. ``faults`` (:class:`Fault`) send
    signals to services at given times after the plant started; each is an Event and is
    listed in ``result["faults"]`` with its wall time.

    SIGTERM to the launcher (from the main thread, where a handler can be installed) ends
    the run early: every service is stopped, the recording is finished and analysed, and the
    result has ``ok: False``, ``error: "stopped by signal"``. Whatever ends the run (an
    exception, KeyboardInterrupt) no service is left running. A recording in several parts (a
    restarted recorder) is analysed whole: ``result["recordings"]`` lists the parts and
    ``recording_complete`` says whether the run's recording is complete (a part cut short by
    a killed recorder before the last is expected; ``incomplete_parts`` names it).
    """
    old = os.umask(0o077)  # every file of the run, its services' too, is the user's alone
    try:
        return _demo(opt)
    finally:
        os.umask(old)


def _make_plan(opt: DemoOptions, spec) -> Plan:
    """Decide where the demo runs and with whose rights, before any process starts."""
    role_configs = dict(parse_role_config(f"{r}={p}") for r, p in opt.role_configs.items())
    out = Path(opt.out)
    previous = fresh_out_dir(out)  # this run's own (a previous run's moved aside, not lost)
    (out / "logs").mkdir(exist_ok=True)
    plan = Plan(out, previous, opt.connect or f"tcp/127.0.0.1:{free_port()}", {}, role_configs)
    plan.signing_key = recording_key(out)
    if not opt.connect:
        if not opt.insecure:  # only this run's sessions, each with its role's rights
            # a realtime run: each session's puts on an agent's keys bounded to a few
            # per period, so an authorised flood is dropped by the router
            rates = (access.rate_limits(robot_names(opt.robots, spec.agent_prefix),
                                        spec.Ts / opt.speed)
                     if opt.clock == "realtime" else None)  # fmt: skip
            plan.secured.update(run_secrets(out, plan.endpoint, _controller_robots(opt, spec),
                                            rates))  # fmt: skip
            plan.router_file = str(plan.secured.pop("router"))
        if opt.router == "embedded":
            plan.router_conf = bus.make_config("router", listen=[plan.endpoint, *opt.listen],
                                               config_file=plan.router_file)  # fmt: skip
    return plan


def _demo(opt: DemoOptions) -> dict:
    """:func:`run_demo`, its umask set: the recipe — what the run is, where and with whose
    rights (:class:`~services.launcher.options.Plan`), the processes started, supervised
    and stopped (:class:`_Supervisor`), the recording read."""
    if opt.router not in ("embedded", "process"):
        raise ValueError(f"router must be embedded or process, not {opt.router!r}")
    if not opt.hung_after_s >= 0:  # (also refuses NaN)
        raise ValueError(f"hung_after_s must be >= 0 (0: never), not {opt.hung_after_s!r}")
    spec = run_spec(opt)  # what the run is (its kind's spec), read before any process starts
    if opt.ros2 and not spec.ros2:
        raise ScenarioError(f"--ros2: a {spec.noun}'s run has no ROS 2 agents")
    plan = _make_plan(opt, spec)
    faults = sorted((f if isinstance(f, Fault) else Fault(*f) for f in opt.faults),
                    key=lambda f: f.after_s)  # fmt: skip
    common = ["--connect", plan.endpoint, *_run_args(opt)]
    result = _result(opt, spec, plan)
    extra = {k: list(v) for k, v in (opt.extra_args or {}).items()}
    sup = _Supervisor(opt, plan, result)
    previous_handler = _install_stop_handler(sup.stop_requested)
    try:
        if opt.router == "process" and not opt.connect:
            listen = [a for ep in [plan.endpoint, *opt.listen] for a in ("--listen", ep)]
            listen += ["--config", plan.router_file] if plan.router_file else []
            sup.child("router", service_argv("router", *listen, *extra.get("router", [])),
                      opt.restart)  # fmt: skip
        with contextlib.ExitStack() as stack:
            if plan.router_conf is not None:
                stack.enter_context(bus.open_session(plan.router_conf))  # the embedded router
            session = sup.connect(stack)
            if opt.insecure and not opt.connect:
                sup.log("insecure", INSECURE_WARNING)
            services, ctrl_names, viewer = _service_commands(opt, spec, plan, common, extra)
            sup.start(session, services)
            sup.supervise(session, faults)
            # the plant published "done"; give the recorder a moment to receive everything
            time.sleep(0.3)
            sup.stop([*ctrl_names, "design", *viewer, "recorder"])
            if viewer:
                result["foxglove"] = _last_json_line(sup.children["foxglove"].log_path)
            sup.log("stopped", json.dumps(result["services"]))
        sup.stop(["router"])
    finally:
        _stop_children(sup.children)
        if previous_handler is not None:
            signal.signal(signal.SIGTERM, previous_handler)
    result["invalid_events"] = sup.invalid_events
    result["wall_time_s"] = time.monotonic() - sup.t0
    # no figures nor report of a run that did not happen (the plant never stepped)
    result["plant_started"] = sup.plant_started.is_set()
    _read_recording(result, plan.recording, plan.out, plan.artefact,
                    opt.report and sup.plant_started.is_set(),
                    read_key(plan.signing_key))  # fmt: skip
    (plan.out / "demo.json").write_text(json.dumps(result, indent=2))
    return result


def _result(opt: DemoOptions, spec, plan: Plan) -> dict:
    """The result a demo fills in (``demo --json``): what it is, where its files are."""
    layout = _write_layout(plan.out, spec, opt) if opt.foxglove is not None else None
    return {
        "ok": False,
        "kind": spec.kind,
        "recording": str(plan.recording),
        "artefact": str(plan.artefact),
        "endpoint": plan.endpoint,
        "secure": None if opt.connect else bool(plan.secured),  # (--connect: the router's own)
        "credentials": str(plan.out / "secrets") if plan.secured else None,
        "foxglove_layout": layout,
        "services": {},
        "faults": [],
        "events": [],
        "previous_run": str(plan.previous) if plan.previous else None,
    }


def _write_layout(out: Path, spec, opt) -> str | None:
    """The live viewer's Foxglove layout, made by the run's kind for its agents
    (``<out>/foxglove-layout.json``), or None when the kind has none."""
    layout = spec.foxglove_layout(robot_names(opt.robots, spec.agent_prefix))
    if layout is None:
        return None
    path = out / "foxglove-layout.json"
    path.write_text(json.dumps(layout, indent=2, ensure_ascii=False) + "\n")
    return str(path)


def fresh_out_dir(out: Path) -> Path | None:
    """Make ``out`` the directory of this run: created (0700) when missing. One that holds a
    previous run (its ``demo.json`` or ``run.mcap``) is moved aside whole to
    ``<out>.<its time>`` — nothing recorded is lost, nothing of it is mixed with this run's
    files — and that path returned. Refused (:class:`~tubempc.errors.ScenarioError`, field
    ``--out``) when ``out`` is a symbolic link, not a directory, belongs to another user or
    is writable by group or others (another local user could then replace what the run
    reads and writes)."""
    if out.is_symlink():
        raise ScenarioError(f"{out} is a symbolic link: give a directory of your own",
                            field="--out")  # fmt: skip
    if not out.exists():
        out.mkdir(parents=True, mode=0o700)
        return None
    if not out.is_dir():
        raise ScenarioError(f"{out} is not a directory", field="--out")
    st = out.stat()
    if st.st_uid != os.getuid():
        raise ScenarioError(f"{out} belongs to another user (uid {st.st_uid}): give a "
                            "directory of your own", field="--out")  # fmt: skip
    if st.st_mode & 0o022:
        raise ScenarioError(f"{out} is writable by group or others (mode "
                            f"{stat.S_IMODE(st.st_mode):04o}): give a directory only you "
                            "can write", field="--out")  # fmt: skip
    marks = [out / "demo.json", out / "run.mcap"]
    if not any(p.exists() for p in marks):
        return None  # empty, or files of the user's own: this run writes only its own
    when = max(p.stat().st_mtime for p in marks if p.exists())
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(when))
    dest = out.with_name(f"{out.name}.{stamp}")
    i = 1
    while dest.exists():
        i += 1
        dest = out.with_name(f"{out.name}.{stamp}-{i}")
    out.rename(dest)
    out.mkdir(mode=0o700)
    return dest


def _service_commands(opt: DemoOptions, spec, plan: Plan, common: list[str],
                      extra: dict) -> tuple[list, list[str], list[str]]:  # fmt: skip
    """The demo's services in start order, the plant last: ``(name, argv, restart, token)``
    each (``token``: its liveliness name, ``None`` for its own), the controllers' names and
    the viewer's (``[]`` or ``["foxglove"]``), where and with whose rights ``plan`` says (a
    role's ``--config`` or ``--credentials``; ``secured``: the roles with credentials of this
    run, none when it is not secured)."""
    role, endpoint, artefact = plan.role, plan.endpoint, plan.artefact
    secured = set(plan.secured)
    out: list = [
        ("recorder",
         service_argv("recorder", *role("recorder"), "--connect", endpoint, "--out",
                      str(plan.recording), "--signing-key", str(plan.signing_key),
                      *extra.get("recorder", [])),
         opt.restart, None),
        ("design",
         service_argv("design", *role("designer"), *common, "--out", str(artefact),
                      *extra.get("design", [])),
         opt.restart, "designer"),
    ]  # fmt: skip
    viewer = []
    if opt.foxglove is not None:
        # the live viewer: the same key space as the recorder (and its role's configuration),
        # its channels advertised for the fleet before step 0
        fox_host, fox_port = opt.foxglove
        argv = service_argv(
            "foxglove",
            *(role("foxglove") if secured else role("recorder")),
            *common,
            "--host",
            str(fox_host),
            "--port",
            str(int(fox_port)),
            "--robots",
            ",".join(robot_names(opt.robots, spec.agent_prefix)),
            "--wait-viewer",
            str(opt.foxglove_wait_s),
            *extra.get("foxglove", []),
        )
        out.append(("foxglove", argv, opt.restart, None))
        viewer = ["foxglove"]
    ctrl_names = []
    shares = _controller_robots(opt, spec)
    for i in range(opt.controllers):
        name = "controller" if opt.controllers == 1 else f"controller{i}"
        args = [
            *role(name if name in secured else "controller"),
            *(["--connect", endpoint, "--from-run"] if opt.controllers_from_run else common),
            "--controller",
            opt.controller or spec.controllers[0],
            "--name",
            name,
            "--artefact",
            str(artefact),
            *extra.get("controller", []),
            # the fleet shared round robin; a controller that knows its robots builds their
            # controllers before it announces itself
            "--robots",
            ",".join(shares[name]),
        ]
        out.append((name, service_argv("controller", *args), opt.restart, None))
        ctrl_names.append(name)
    plant_args = [
        *role("plant"),
        *common,
        "--robots",
        str(opt.robots),
        "--clock",
        opt.clock,
        "--speed",
        str(opt.speed),
        "--require",
        ",".join([*ctrl_names, "recorder", "designer", *viewer]),
        *opt.extra_plant_args,
        *extra.get("plant", []),
    ]
    if opt.max_steps is not None:
        plant_args += ["--max-steps", str(opt.max_steps)]
    if viewer:  # the viewer may wait for a client before it announces itself
        plant_args += ["--wait-peers", str(max(60.0, opt.foxglove_wait_s + 30.0))]
    plant = "plant"
    if opt.ros2:
        # the robots on ROS 2 (their simulators behind rmw_zenoh topics), and the bridge as the
        # run's plant: both on this run's router, the ROS side with the ros2 role's rights
        mapping = _ros2_mapping(artefact.parent / "ros2-mapping.json", opt, spec)
        ros_role = role("ros2") if "ros2" in secured else []
        out.append(("ros2-robot", service_argv(
            "ros2-robot", *ros_role, "--connect", endpoint, *_run_args(opt), "--robots",
            str(opt.robots), "--mapping", str(mapping)), opt.restart, None))  # fmt: skip
        ros_side = (["--ros-config", ros_role[1]] if ros_role
                    else ["--ros-connect", endpoint])  # fmt: skip
        plant = "ros2-bridge"
        plant_args += ["--mapping", str(mapping), *ros_side, "--wait-robot", "60"]
    out.append(("plant", service_argv(plant, *plant_args), False, None))
    return out, ctrl_names, viewer


def _ros2_mapping(path: Path, opt: DemoOptions, spec) -> Path:
    """The demo's ROS 2 mapping (``docs/ros2.md``; the kind's topics for its simulated
    agents), written for the simulated agents and the bridge alike."""
    path.write_text(json.dumps(spec.ros2_demo_mapping(robot_names(opt.robots, spec.agent_prefix)),
                               indent=2) + "\n")  # fmt: skip
    return path


def _run_args(opt: DemoOptions) -> list[str]:
    """The arguments that say what the run is, as every service of the demo takes them (the
    run's kind says its own: :func:`tubempc.kinds.option_args`)."""
    return kinds.option_args(opt)


def _read_recording(result: dict, recording: Path, out: Path, artefact: Path,
                    report: bool, key: bytes | None = None) -> None:  # fmt: skip
    """What the run's recording says, into ``result``: its parts and their completeness, the
    recorder's statistics, the metrics (from the plant's record; ``metrics.json``), what its
    signatures say (checked with the run's ``key``), the figures and report (with
    ``report``), and whether the run is ``ok``."""
    parts = recording_parts(recording)
    if parts:
        try:
            _analyse(result, parts, out, artefact, report, key)
        except Exception as e:  # noqa: BLE001 - the run's files and results stay
            result["error"] = f"the recording could not be analysed: {type(e).__name__}: {e}"
            result["ok"] = False
    else:
        result["error"] = result.get("error", "no recording was written")


def _analyse(result: dict, parts: list[Path], out: Path, artefact: Path, report: bool,
             key: bytes | None) -> None:  # fmt: skip
    """:func:`_read_recording` of a run with a recording."""
    run = load(parts, key)  # every part, in order: a restarted recorder continued in the next
    reports = run.report.parts
    result["recordings"] = [
        {
            "path": str(pt),
            "complete": r.complete,
            "messages": r.messages,
            "loss_bound_s": r.loss_bound_s,
            "error": r.error,
        }
        for pt, r in zip(parts, reports)
    ]
    result["recording_parts"] = len(parts)
    result["incomplete_parts"] = run.report.incomplete_parts
    result["recording_complete"] = run.report.complete
    result["signature"] = run.report.signature
    stats_file = stats_path_for(parts[-1])
    if stats_file.exists():
        result["recorder"] = json.loads(stats_file.read_text())
    result["metrics"] = run.metrics() if run.described else {}
    (out / "metrics.json").write_text(json.dumps(result["metrics"], indent=2))
    if report:
        result["figures"] = _figures(run, out, artefact)
        result["report"] = _html_report(run, out / "report.html")
    plant_ok = result["services"].get("plant", {}).get("exit") == 0
    result["coverage"] = run.coverage()
    # a killed recorder leaves a part cut short; the one that finished the run is last.
    # A record without the run's announcement has no metrics: no run was recorded.
    result["ok"] = bool(plant_ok and run.report.complete and "error" not in result
                        and run.described
                        and run.report.signature["status"] in ("verified", "unsigned"))


def _last_json_line(path: Path) -> dict | None:
    """The last line of a service's log that is a JSON object (the statistics it prints)."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("{"):
            with contextlib.suppress(ValueError):
                return json.loads(line)
    return None


def _figures(run, out: Path, artefact: Path | None = None) -> list[str]:
    try:
        design = None
        if artefact is not None and Path(artefact).exists():
            design = load_artefact(artefact)  # the run's own design (a system's sets figure)
        return [str(p) for p in report.figures(run, out, design)]
    except Exception as e:  # noqa: BLE001 - a figure must not lose the run's results
        return [f"figures failed: {type(e).__name__}: {e}"]


def _html_report(run, path: Path) -> str | None:
    """The self-contained HTML report of the run (``tubempc report``), or None if it failed."""
    try:
        return str(report.write_report(run, path))
    except Exception:  # noqa: BLE001 - a report must not lose the run's results
        return None


def summary(result: dict) -> str:
    lines = [f"recording: {result['recording']}"]
    if result.get("previous_run"):
        lines.insert(0, f"(the previous run in that directory moved to {result['previous_run']})")
    if Path(result["artefact"]).exists():  # (not written when the design could not be made)
        lines.append(f"artefact:  {result['artefact']}")
    if result.get("report"):
        lines.append(f"report:    {result['report']}")
    if result.get("foxglove_layout"):
        lines.append(f"layout:    {result['foxglove_layout']} (Foxglove: Layouts, Import)")
    met = result.get("metrics") or {}
    robots = met.get("robots", {"r0": met} if met else {})
    robots = {r: robots[r] for r in sorted(robots, key=keys.robot_order)}
    if robots:
        lines += kinds.named(result.get("kind", "robot")).summary_lines(robots)
    if "error" in result:
        lines.append(f"error: {result['error']}")
    lines.append("ok" if result.get("ok") else "FAILED")
    return "\n".join(lines)
