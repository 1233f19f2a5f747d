"""The demo launcher: every service as its own OS process, on an embedded Zenoh router.

``run_demo`` opens a Zenoh session in router mode in this process (the embedded router; or
connects to an external one). The embedded router is secured by default: it accepts only the
sessions of this run, by user and password made afresh for each run, and applies the access
control of ``deploy/security/`` per role (:func:`run_secrets`; ``insecure=True`` opts out).
It starts ``tubempc recorder``, ``tubempc design``, ``tubempc controller`` (one or more),
with ``foxglove`` set the live viewer ``tubempc foxglove``, and ``tubempc plant`` as child
processes, supervises them
(a service other than the plant that dies is restarted with backoff, and the restart is an
event on the record), waits for the plant to finish the scenario, stops the others with
SIGTERM, and analyses the recording. Everything lands in the output directory.

A package in three rooms: :mod:`~services.launcher.options` (the demo's options, faults,
roles, its plan as data, and the per-run secrets), :mod:`~services.launcher.supervision`
(the children: their command lines, start, stop, restart, the hung and stuck ones killed,
faults injected) and :mod:`~services.launcher.demo` (the recipe: the run's plan made, the
services' commands, the run, the recording read back and reported). Every public name is here too.
"""

from .demo import fresh_out_dir, recording_parts, run_demo, summary
from .options import (
    INSECURE_WARNING,
    ROLES,
    DemoOptions,
    Fault,
    parse_fault,
    parse_role_config,
    recording_key,
    run_secrets,
)
from .supervision import free_port, service_argv

__all__ = [
    "DemoOptions",
    "Fault",
    "parse_fault",
    "run_demo",
    "summary",
    "free_port",
    "service_argv",
    "recording_parts",
    "recording_key",
    "fresh_out_dir",
    "parse_role_config",
    "run_secrets",
    "ROLES",
    "INSECURE_WARNING",
]
