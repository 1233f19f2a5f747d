"""The loop's rules in one process: the controller side (:mod:`.session`), the plant side
(:mod:`.plant`), and when a service reports what it refused (:mod:`.report`)."""

from .report import RejectionReport
from .session import ControllerSession, ControllerStats, Step

__all__ = ["ControllerSession", "ControllerStats", "Step", "RejectionReport"]
