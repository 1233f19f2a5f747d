"""Systems a user describes: linear time-varying models with their sets, weights and
parameter schedules (:mod:`.description`), read from TOML files or ``module:function``
(:mod:`.file`), and run in one process (:mod:`.run`). See ``docs/systems.md``."""

from .description import Schedule, System
from .file import list_systems, load_system, system_from_dict
from .run import StartOutsideWarning, SystemRun, simulate_system, system_controller

__all__ = [
    "System",
    "Schedule",
    "load_system",
    "system_from_dict",
    "list_systems",
    "SystemRun",
    "simulate_system",
    "system_controller",
    "StartOutsideWarning",
]
