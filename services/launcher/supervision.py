"""The demo's processes and their supervision: how a service's command line is made, the
children started, stopped, restarted with backoff, killed when hung (gone from the
liveliness tokens) or stuck (no heartbeat), and the faults injected on schedule."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from tubempc.loop.intake import ITEM_OVERHEAD, Intake
from tubempc.wire import keys
from tubempc.wire import messages as m

from .. import bus
from ..common import EXIT_NO_RESTART, EventLog, ServiceProcess, read_credentials
from .options import DemoOptions, Plan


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


class _Child(ServiceProcess):
    """A supervised service process: its restarts and what the launcher knows of its
    liveliness token and heartbeat (:class:`services.common.ServiceProcess` runs it)."""

    def __init__(
        self,
        name: str,
        argv: list[str],
        log_dir: Path,
        restart: bool,
        backoff_s: float = 0.5,
        token: str | None = None,
    ):
        self.restart, self.backoff_s = restart, backoff_s
        self.token = token  # the service name of its liveliness token
        self.restarts = 0
        self.next_start = 0.0
        super().__init__(name, argv, log_dir, new_session=True)

    def start(self) -> None:
        # its token: seen since this start? since when (monotonic s)? gone since when?
        self.seen_alive, self.alive_since, self.lost_at = False, 0.0, None
        self.last_beat: float | None = None  # its heartbeat: last heard (monotonic s)
        self.ending = False  # it announced its end (its token goes away on purpose)
        super().start()

    def stop(self, timeout_s: float = 15.0) -> int | None:
        return super().stop(timeout_s)


def _install_stop_handler(flag: threading.Event):
    """Make SIGTERM set ``flag``; the previous handler (to restore), or None if no handler
    could be installed (not the main thread: ``signal.signal`` works only there)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def on_sigterm(signum, frame) -> None:
        flag.set()

    try:
        previous = signal.signal(signal.SIGTERM, on_sigterm)
    except ValueError:
        return None
    return signal.SIG_DFL if previous is None else previous


def _stop_children(children: dict[str, _Child], timeout_s: float = 10.0) -> None:
    """Stop every child still running: the plant first, the recorder and the router last
    (SIGTERM, then SIGKILL after ``timeout_s``)."""
    last = ["recorder", "router"]
    order = ["plant", *(n for n in children if n not in ("plant", *last)), *last]
    for name in order:
        c = children.get(name)
        if c is None:
            continue
        try:
            c.stop(timeout_s)
        except (subprocess.TimeoutExpired, OSError):
            pass  # unkillable (uninterruptible sleep): nothing more a launcher can do


HEARD_MAX = 4096
"""Liveliness changes and heartbeats the launcher keeps until its loop reads them (every
50 ms); a flood beyond is dropped and counted, never queued without end: any peer with the
run's credentials may declare tokens and publish beats on made-up names."""
HEARD_KEYS_MAX = 256
"""Service names heard at all (a demo has a dozen) beyond the launcher's own services, which
are heard whatever came first (``Intake.reserve``)."""
HEARD_KEY_MAX_BYTES = 64 * (ITEM_OVERHEAD + 1)
"""At most 64 items of one name queued: a flood on one name leaves room for the others."""


def _heard() -> Intake:
    """The launcher's bounded intake of what it hears of its services."""
    return Intake(HEARD_MAX, 0, HEARD_KEY_MAX_BYTES, HEARD_KEYS_MAX)


#: After every service's token went away together (a router restart), how much longer each
#: one has to come back before it may count as hung (on top of ``hung_after_s``).
REJOIN_S = 5.0


def _kill_hung(session, children, liveliness, hung_after_s, now, log, result) -> None:
    """SIGKILL a service whose process runs but whose liveliness token has been gone for
    ``hung_after_s`` (frozen: SIGSTOPped, swapped out, cut off from the router; Zenoh drops
    its token after the service's lease, 10 s by default). The restart rules then apply as to
    any exit. The loss is confirmed by a liveliness query, and only acted on while another
    service's token has stayed declared since before it: when every token went away at once
    (this launcher cut off, a router restarting or hung), killing services would not help, and
    each service gets ``REJOIN_S`` more from then to be back. A service that announced its end
    (the plant's ``finished``) is left to exit."""
    by_token = {c.token: c for c in children.values()}
    for svc, flag, _ts, t_ns, _size in liveliness.take():
        c, t = by_token.get(svc), t_ns / 1e9
        if c is None:
            continue
        if flag:  # (b"\x01": declared, b"": gone)
            c.seen_alive, c.alive_since, c.lost_at = True, t, None
        elif c.seen_alive and c.lost_at is None:
            c.lost_at = t
    suspects = [
        c
        for c in children.values()
        if c.lost_at is not None
        and now - c.lost_at >= hung_after_s
        and not c.ending
        and c.poll() is None
    ]
    if not suspects:
        return
    try:
        present = bus.alive_services(session)
    except Exception as e:  # noqa: BLE001 - supervision must not end the run: look again later
        log("error", f"liveliness query failed: {type(e).__name__}: {e}")
        present = set()
    # Witnesses: services whose token stayed declared all along (not suspects of this round,
    # not back from a loss: a returning token's continuity is unknown).
    witnesses = [
        o
        for o in children.values()
        if o.token in present and o.seen_alive and o.lost_at is None and o not in suspects
    ]
    for c in suspects:
        if c.token in present:  # back (its token's return is on its way)
            c.lost_at, c.alive_since = None, now
            continue
        if not any(o.alive_since < c.lost_at for o in witnesses):
            c.lost_at = now + REJOIN_S  # everyone went away together: time to reconnect
            continue
        lost_s = now - c.lost_at
        c.proc.kill()
        c.lost_at, c.seen_alive = None, False
        result.setdefault("hung", []).append(
            {"service": c.name, "pid": c.proc.pid, "lost_s": round(lost_s, 2)}
        )
        log(
            "service_hung",
            f"{c.name} (pid {c.proc.pid}): its liveliness token gone {lost_s:.1f} s while the "
            "process runs; killed",
        )


def _kill_stuck(children, beats, stuck_after_s, now, log, result) -> None:
    """SIGKILL a service whose process runs and whose application heartbeat
    (``tubempc/beat/<service>``, from its own loop) has been silent for ``stuck_after_s``
    after it was heard: its loop is stuck (a deadlock) although its Zenoh session, and so its
    liveliness token, lives on. Only while another service's heartbeat is still heard (when
    every beat stops together the launcher is cut off, not the service); the restart rules
    then apply as to any exit."""
    by_token = {c.token: c for c in children.values()}
    for svc, _data, _ts, t_ns, _size in beats.take():
        c = by_token.get(svc)
        if c is not None and c.poll() is None:
            c.last_beat = t_ns / 1e9
    heard = [c for c in children.values() if c.last_beat is not None]
    for c in heard:
        if now - c.last_beat < stuck_after_s or c.ending or c.poll() is not None:
            continue
        if not any(now - o.last_beat < stuck_after_s / 2 for o in heard if o is not c):
            continue  # nobody is heard: the launcher's own link, not this service
        silent_s = now - c.last_beat
        c.proc.kill()
        c.last_beat = None
        result.setdefault("stuck", []).append(
            {"service": c.name, "pid": c.proc.pid, "silent_s": round(silent_s, 2)}
        )
        log(
            "service_stuck",
            f"{c.name} (pid {c.proc.pid}): no heartbeat for {silent_s:.1f} s while its process "
            "runs; killed",
        )


class _Supervisor:
    """One demo's processes and what the launcher hears of them: the plant's events, the
    services' liveliness and heartbeats; it starts them, restarts what exits or hangs,
    injects the faults, and stops them (:func:`_demo` is the recipe that drives it)."""

    def __init__(self, opt: DemoOptions, plan: Plan, result: dict):
        self.opt, self.plan, self.result = opt, plan, result
        self.t0 = time.monotonic()
        self.children: dict[str, _Child] = {}
        self.stop_requested = threading.Event()
        self.plant_started = threading.Event()
        self.plant_ending = threading.Event()  # its token goes away on purpose from then on
        self.plant_started_at = 0.0
        self.invalid_events = 0
        self.liveliness = _heard()  # (service, b"\x01" declared / b"" gone, monotonic ns)
        self.beats = _heard()  # (service, b"", monotonic ns)
        self._log = None

    def child(self, name: str, argv: list[str], restart: bool, token: str | None = None) -> None:
        self.children[name] = _Child(name, argv, self.plan.logs, restart,
                                     self.opt.restart_backoff_s, token or name)  # fmt: skip
        for heard in (self.liveliness, self.beats):  # its own, whatever else is heard first
            heard.reserve([token or name])

    def log(self, kind: str, text: str = "") -> None:
        self.result["events"].append(
            {"t_s": round(time.monotonic() - self.t0, 3), "kind": kind, "text": text[:500]}
        )
        if self._log is not None:
            self._log(kind, text)

    def on_plant_event(self, r: bus.Received) -> None:  # a Zenoh thread: decode, note, return
        try:
            ev = m.decode(r.payload, m.Event)
        except m.MessageError:
            self.invalid_events += 1
            return
        if ev.kind == "started" and not self.plant_started.is_set():
            self.plant_started_at = time.monotonic()
            self.plant_started.set()
        elif ev.kind in ("finished", "stopped"):
            self.plant_ending.set()

    def on_beat(self, r: bus.Received) -> None:  # a Zenoh thread: note, return
        try:
            self.beats.note(keys.service_of(r.key), b"", time.monotonic_ns())
        except m.MessageError:
            pass

    def connect(self, stack: contextlib.ExitStack):
        """The launcher's session (its role's rights) and what it listens to."""
        plan = self.plan
        own = plan.role_configs.get("launcher")  # (a file keeps its own mode: client)
        wait_s = min(30.0, self.opt.timeout_s)  # the router is up (or embedded) by now
        conf = bus.make_config(
            None if own else "client", connect=[plan.endpoint], config_file=own,
            connect_timeout_ms=int(wait_s * 1000),
            credentials=read_credentials(str(plan.secured["launcher"])) if plan.secured else None,
        )  # fmt: skip
        try:
            session = stack.enter_context(bus.open_session(conf))
        except bus.ZenohError as e:
            raise ConnectionError(
                f"the launcher could not connect to {plan.endpoint} within {wait_s:g} s (is the "
                "router up? a secured router refuses a launcher without credentials: "
                f"--role-config launcher=FILE): {' '.join(str(e).split())[:300]}"
            ) from e
        stack.callback(bus.close, bus.subscribe(session, keys.events("plant"),
                                                self.on_plant_event))  # fmt: skip
        self._log = EventLog(session, "launcher")
        stack.callback(bus.close, bus.watch_alive(
            session, None,
            lambda svc, alive: self.liveliness.note(svc, b"\x01" if alive else b"",
                                                    time.monotonic_ns()),
        ))  # fmt: skip
        stack.callback(bus.close, bus.subscribe(session, keys.all_beats(), self.on_beat))
        return session

    def start(self, session, services: list) -> None:
        for name, argv, restart, token in services:  # (the plant last)
            self.child(name, argv, restart, token)
            if name == "design":
                # Every other service's first events are recorded: they start once the
                # recorder (started first, the design beside it) has subscribed.
                _await_alive(session, self.children["recorder"], self.stop_requested, self.log)
        self.log("started", json.dumps({k: c.argv for k, c in self.children.items()}))

    def _stop_plant(self, why: str) -> None:
        self.log("error", why)
        self.result["error"] = why
        self.children["plant"].stop()

    def supervise(self, session, faults: list) -> None:
        """Until the plant exits: faults due, hung and stuck services killed, exited ones
        restarted; a signal, the timeout or a service that cannot run stops the plant."""
        opt, children, result = self.opt, self.children, self.result
        plant, pending = children["plant"], list(faults)
        while plant.poll() is None:
            now = time.monotonic()
            if self.stop_requested.is_set():
                self._stop_plant("stopped by signal")
                break
            if now - self.t0 > opt.timeout_s:
                self._stop_plant(f"timeout after {opt.timeout_s} s")
                break
            if self.plant_started.is_set():
                _inject_due_faults(pending, now - self.plant_started_at, children, self.log,
                                   result)  # fmt: skip
            plant.ending = self.plant_ending.is_set()
            if opt.hung_after_s > 0:
                _kill_hung(session, children, self.liveliness, opt.hung_after_s, now, self.log,
                           result)  # fmt: skip
            if opt.stuck_after_s > 0:
                _kill_stuck(children, self.beats, opt.stuck_after_s, now, self.log, result)
            refused = _restart_exited(children, now, self.log)
            if refused:  # deterministic: stop now, say why (not a restart per backoff)
                self._stop_plant(refused)
                break
            time.sleep(0.05)
        if plant.poll() == EXIT_NO_RESTART and "error" not in result:
            result["error"] = _cannot_run(plant)
        result["services"]["plant"] = {"exit": plant.poll()}
        for f in pending:
            self.log("error", f"fault {f} not injected: the plant finished first")
        result["faults_not_injected"] = [dataclasses.asdict(f) for f in pending]
        self.log("plant_exited", f"plant exited with {plant.poll()}; stopping the services")

    def stop(self, names: list[str]) -> None:
        for name in names:
            if name in self.children:
                code = self.children[name].stop()
                self.result["services"][name] = {"exit": code,
                                                 "restarts": self.children[name].restarts}


def _inject_due_faults(pending: list, since_plant_s: float, children: dict, log,
                       result: dict) -> None:  # fmt: skip
    """Send the signals of the faults of ``pending`` (sorted by time) that are due
    ``since_plant_s`` after the plant started; each is logged and listed in
    ``result["faults"]``, one for a service not running is logged as an error."""
    while pending and since_plant_s >= pending[0].after_s:
        f = pending.pop(0)
        c = children.get(f.service)
        if c is None or c.proc is None or c.poll() is not None:
            log("error", f"fault {f}: no running service {f.service!r}")
            continue
        c.proc.send_signal(getattr(signal, f.signal))
        result["faults"].append(
            {
                "service": f.service,
                "signal": f.signal,
                "pid": c.proc.pid,
                "after_s": f.after_s,
                "wall_ns": time.time_ns(),
            }
        )
        log("fault", f"{f.signal} sent to {f.service} (pid {c.proc.pid})")


RECORDER_WAIT_S = 30.0
"""How long the launcher waits for the recorder's liveliness token before it starts the
controllers and the plant [s] (then it starts them anyway: the plant waits for the recorder)."""


def _await_alive(session, c: _Child, stop: threading.Event, log,
                 timeout_s: float = RECORDER_WAIT_S) -> bool:  # fmt: skip
    """Wait until ``c``'s liveliness token is declared (True), it exited, a stop was asked or
    ``timeout_s`` passed (False; logged)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set() and c.poll() is None:
        if c.token in bus.alive_services(session, timeout_s=0.5):
            return True
        time.sleep(0.05)
    log("waiting", f"{c.name} not alive after {timeout_s:g} s: the others start anyway")
    return False


def _restart_exited(children: dict, now: float, log) -> str | None:
    """Restart every restartable service but the plant that exited: after its backoff
    (doubling per restart, at most 8 s), with a ``service_died`` and a ``restart`` Event.
    A service that exited with :data:`~services.common.EXIT_NO_RESTART` (what it was given
    cannot work) is not restarted: the reason it gave is returned (the run stops)."""
    for name, c in children.items():
        if name == "plant" or c.poll() is None:
            continue
        if c.poll() == EXIT_NO_RESTART:
            return _cannot_run(c)
        if not c.restart:
            continue
        if c.next_start == 0.0:
            c.next_start = now + min(8.0, c.backoff_s * 2**c.restarts)
            log("service_died", f"{name} exited with {c.poll()}")
        elif now >= c.next_start:
            c.restarts += 1
            c.next_start = 0.0
            c.start()
            log("restart", f"{name} restart #{c.restarts} (pid {c.proc.pid})")


def _cannot_run(c: _Child) -> str:
    """Why a service that exited with ``EXIT_NO_RESTART`` cannot run: its own last error."""
    return f"{c.name} cannot run: {_error_line(c.log_path) or 'see ' + str(c.log_path)}"


def _error_line(path: Path) -> str | None:
    """The last error a service printed in its log (``tubempc <command>: error: ...``)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 65536))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("tubempc ") and ": error: " in line:
            return line.split(": error: ", 1)[1].strip()[:1000]
    return None
