"""Small pieces every service shares: an event publisher with its own sequence, waiting for
peers by liveliness, and the Zenoh options of the command line."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterable
from pathlib import Path

from tubempc import kinds
from tubempc.errors import ScenarioError, TubeMPCError
from tubempc.wire import messages as m

from . import bus

__all__ = [
    "EventLog",
    "Heartbeat",
    "BEAT_PERIOD_S",
    "declare_ready",
    "notify_systemd",
    "wait_for_services",
    "add_zenoh_arguments",
    "config_from_args",
    "read_credentials",
    "run_spec",
]


class EventLog:
    """Publishes :class:`~tubempc.wire.messages.Event` records of one service, in sequence."""

    def __init__(self, session, service: str):
        self.service = service
        self._pub = bus.events_publisher(session, service)
        self._seq = 0

    def make(self, kind: str, text: str = "") -> m.Event:
        """The next event of this service (its sequence number taken), not published: for a
        service that records it itself (the recorder's last one)."""
        msg = m.Event(
            seq=self._seq,
            stamp_ns=time.time_ns(),
            service=self.service,
            kind=kind,
            text=text[: m.MAX_TEXT_LEN],
        )
        self._seq += 1
        return msg

    def __call__(self, kind: str, text: str = "") -> None:
        msg = self.make(kind, text)
        try:
            bus.put_message(self._pub, msg)
        except Exception:  # noqa: BLE001 - an event must never take the service down
            pass


BEAT_PERIOD_S = 0.5
"""How often a service's loop publishes its heartbeat [s]."""

EXIT_NO_RESTART = 3
"""The exit code of a service that stopped on what it was given (an error of
:data:`tubempc.errors.NO_RESTART`: an infeasible design, a bad scenario or system file):
running it again would fail alike, so a supervisor does not restart it (the demo's launcher
stops the run; systemd: ``RestartPreventExitStatus=3``). Any other failure exits with 1."""

SERVICES = frozenset({"router", "design", "controller", "plant", "recorder", "foxglove",
                      "ros2-bridge", "ros2-robot"})  # fmt: skip
"""The commands that are services (supervised, restarted on failure)."""

BLOCK_SIGNAL = signal.SIGUSR1
"""Fault injection (``tubempc demo --fault controller@3:SIGUSR1``): a service that gets it
blocks its loop for good at its next beat, while its Zenoh session lives on: what a deadlock
looks like from outside (tests of the heartbeat supervision)."""


def notify_systemd(state: str) -> bool:
    """Tell systemd how the service is (``READY=1``, ``WATCHDOG=1``) when it runs the
    service as ``Type=notify`` (its ``$NOTIFY_SOCKET``: a datagram per message, which is the
    whole protocol, ``sd_notify(3)``). Returns whether it was sent; never raises."""
    addr = os.environ.get("NOTIFY_SOCKET", "")
    if not addr:
        return False
    if addr.startswith("@"):  # an abstract socket
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.sendto(state.encode(), addr)
    except OSError:
        return False
    return True


def declare_ready(session, service: str):
    """The service is ready: declare its liveliness token ``tubempc/alive/<service>`` (what
    peers, the launcher and compose's healthcheck wait for) and tell systemd (``READY=1``).
    Returns the token."""
    token = bus.declare_alive(session, service)
    notify_systemd("READY=1")
    return token


class Heartbeat:
    """A service's application heartbeat: :meth:`beat` from the service's own loop publishes a
    :class:`~tubempc.wire.messages.Heartbeat` on ``tubempc/beat/<service>`` once per ``period_s``.
    A loop that is stuck stops beating although Zenoh's threads keep the session's lease (and
    the liveliness token) alive: the launcher restarts such a service (``docs/reliability.md``),
    and so does systemd: each beat is also its watchdog's ping (``WATCHDOG=1``).
    """

    def __init__(self, session, service: str, period_s: float = BEAT_PERIOD_S):
        self.service = service
        self.period_s = period_s
        self._pub = bus.beat_publisher(session, service)
        self._seq = 0
        self._next = 0.0
        self._blocked = threading.Event()
        if threading.current_thread() is threading.main_thread():
            try:
                signal.signal(BLOCK_SIGNAL, lambda signum, frame: self._blocked.set())
            except (ValueError, OSError):
                pass

    def beat(self) -> None:
        """Publish a beat if one is due (cheap otherwise). Never raises."""
        if self._blocked.is_set():  # fault injection: this loop is stuck from now on
            threading.Event().wait()
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.period_s
        msg = m.Heartbeat(seq=self._seq, stamp_ns=time.time_ns(), service=self.service)
        self._seq += 1
        try:
            bus.put_message(self._pub, msg)
        except Exception:  # noqa: BLE001 - a beat must never take the service down
            pass
        notify_systemd("WATCHDOG=1")


def wait_for_services(
    session, names: Iterable[str], timeout_s: float, stop: threading.Event | None = None
) -> set[str]:
    """Wait until a liveliness token ``tubempc/alive/<name>*`` is seen for every prefix in
    ``names``; return the prefixes still missing when ``timeout_s`` ran out (empty: all seen)."""
    wanted = set(names)
    seen: set[str] = set()
    lock = threading.Lock()
    done = threading.Event()

    def on_change(service: str, alive: bool) -> None:
        with lock:
            for w in wanted:
                if alive and service.startswith(w):
                    seen.add(w)
            if seen >= wanted:
                done.set()

    if not wanted:
        return set()
    sub = bus.watch_alive(session, None, on_change, history=True)
    try:
        deadline = time.monotonic() + timeout_s
        while not done.wait(0.05):
            if time.monotonic() > deadline or (stop is not None and stop.is_set()):
                break
    finally:
        bus.close(sub)
    with lock:
        return wanted - seen


def add_zenoh_arguments(p: argparse.ArgumentParser, default_mode: str = "client") -> None:
    """``--connect``, ``--listen``, ``--config``, ``--mode`` for every service."""
    g = p.add_argument_group("zenoh")
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="router or peer to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on"
    )
    g.add_argument("--config", metavar="FILE", help="Zenoh configuration file (JSON5)")
    g.add_argument(
        "--credentials",
        metavar="FILE",
        help="user and password for an authenticating router, applied on top of --config: a "
        "JSON Zenoh configuration with transport.auth.usrpwd.{user,password} (what "
        "`tubempc demo` writes for each role of a run in OUT/secrets/)",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help=f"Zenoh mode (default: the config file's, else {default_mode})",
    )
    p.set_defaults(_default_mode=default_mode)


def config_from_args(args):
    """The ``zenoh.Config`` of a service's command line. A configuration Zenoh refuses (a file
    that is missing or not JSON5, a wrong type, a malformed endpoint) raises
    :class:`~tubempc.errors.ScenarioError` naming the option, so the CLI prints one line and
    exits with 1 instead of a traceback."""
    mode = args.mode or (None if args.config else args._default_mode)
    credentials = None
    if getattr(args, "credentials", None):
        credentials = read_credentials(args.credentials)
    try:
        return bus.make_config(
            mode, args.connect, args.listen, args.config, credentials=credentials
        )
    except ValueError:
        raise
    except bus.ZenohError as e:
        option = "--config" if args.config else "--connect/--listen"
        detail = " ".join(str(e).split(" at /")[0].split())[:400]
        where = f" {args.config}" if args.config else ""
        raise ScenarioError(f"invalid Zenoh configuration{where}: {detail}", field=option) from e


def read_credentials(path: str) -> tuple[str, str]:
    """``(user, password)`` from a JSON Zenoh configuration's ``transport.auth.usrpwd``;
    :class:`~tubempc.errors.ScenarioError` naming ``--credentials`` if it has none."""
    try:
        with open(path) as fh:
            auth = json.load(fh)["transport"]["auth"]["usrpwd"]
        user, password = auth["user"], auth["password"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ScenarioError(
            f"{str(path)[:200]}: no transport.auth.usrpwd user and password in a JSON file "
            f"({type(e).__name__}: {str(e)[:100]})",
            field="--credentials",
        ) from e
    if not (isinstance(user, str) and isinstance(password, str)):
        raise ScenarioError(f"{str(path)[:200]}: user and password must be strings",
                            field="--credentials")
    return user, password


class ServiceProcess:
    """A service started as a process of its own, its output in ``log_dir/<name>.log``;
    stopped with SIGTERM (and SIGCONT, so that a stopped process handles it), then SIGKILL.
    ``new_session``: its own process group, so that a Ctrl-C on the terminal reaches only the
    parent, which then stops every service cleanly."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, *, new_session: bool = False):
        self.name, self.argv, self.new_session = name, argv, new_session
        self.log_path = Path(log_dir) / f"{name}.log"
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                self.argv,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=self.new_session,
            )

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """Its exit code (None if it never started)."""
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(signal.SIGTERM)
        with contextlib.suppress(ProcessLookupError):
            self.proc.send_signal(signal.SIGCONT)  # a SIGSTOPped service handles it at once
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(5)

    def tail(self, chars: int = 800) -> str:
        """The end of its log."""
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""


def run_spec(args):
    """The run of ``--run`` (any kind's description), of the kind whose option is given
    (``--system``: any system), or the fallback (``--scenario``: the robot's), with the
    overrides (an argparse namespace or the demo's options): a
    :class:`tubempc.loop.spec.RunSpec` that runs the controller asked for
    (:func:`tubempc.kinds.from_options`)."""
    spec = kinds.from_options(args)
    controller = getattr(args, "controller", None)
    if controller is not None:
        try:
            spec.check_controller(controller)
        except ValueError as exc:
            raise TubeMPCError(f"--controller {controller}: {exc}") from None
    return spec


def told_run(args) -> bool:
    """Was the run given (``--run``, ``--system`` or a ``--scenario`` of one's own)? A service
    that can learn it from the bus (the live viewer) uses the default scenario only when told."""
    return bool(getattr(args, "run", None) or getattr(args, "system", None)
                or getattr(args, "scenario_given", False))  # fmt: skip
