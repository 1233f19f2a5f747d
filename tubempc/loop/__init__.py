"""The loop's rules in one process: the controller side (:mod:`.session`)."""

from .session import ControllerSession, ControllerStats, Step

__all__ = ["ControllerSession", "ControllerStats", "Step"]
