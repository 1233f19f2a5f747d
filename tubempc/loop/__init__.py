"""The loop's rules in one process: the controller side (:mod:`.session`), the plant side
(:mod:`.plant`), the run's bounds on a step (:mod:`.admission`), the reference that waits for a
stopped agent (:mod:`.progress`), what a run is (:mod:`.spec`, the protocol of a kind of run),
and when a service reports what it refused (:mod:`.report`)."""

from .report import RejectionReport
from .session import Batch, ControllerSession, ControllerStats

__all__ = ["ControllerSession", "ControllerStats", "Batch", "RejectionReport"]
