"""Exceptions of tubempc, in one place.

Every error the library raises on purpose is a :class:`TubeMPCError`; each one also
subclasses the builtin a caller would expect (``ValueError`` for bad input,
``RuntimeError`` for a computation that failed), so ``except ValueError`` still works.
"""

from __future__ import annotations

__all__ = [
    "TubeMPCError",
    "DimensionError",
    "EmptySetError",
    "UnboundedSetError",
    "DesignError",
    "DesignInfeasibleError",
    "DesignInaccurateError",
    "ArtefactError",
    "MessageError",
    "ScenarioError",
    "SystemFileError",
    "RecordingError",
    "SolverError",
    "NO_RESTART",
    "cures_by_restart",
]


class TubeMPCError(Exception):
    """Base class of all tubempc errors."""


class DimensionError(TubeMPCError, ValueError):
    """An array has the wrong shape; the message names the argument."""


class EmptySetError(TubeMPCError, ValueError):
    """A set that must not be empty is empty (for example a tightened constraint set)."""


class UnboundedSetError(TubeMPCError, ValueError):
    """An operation that needs a bounded set (vertices, Minkowski sum, ...) got an unbounded one."""


class DesignError(TubeMPCError, RuntimeError):
    """The offline design failed: an infeasible LMI, a failed verification, an empty Omega."""


class DesignInfeasibleError(DesignError):
    """The design problem has no solution. ``certificate`` holds the evidence (a vertex
    with an unstabilisable mode, or the solvers' infeasibility status)."""

    def __init__(self, message: str, certificate: dict | None = None):
        super().__init__(message)
        self.certificate = dict(certificate or {})


class DesignInaccurateError(DesignError):
    """A solver returned an answer that fails the independent check. ``margin`` is the
    smallest violation found (``lambda_max`` of (15)), ``bound`` the tolerance it exceeds."""

    def __init__(self, message: str, margin: float = float("nan"), bound: float = float("nan")):
        super().__init__(message)
        self.margin = float(margin)
        self.bound = float(bound)


class SolverError(TubeMPCError, RuntimeError):
    """A numerical solver could not be used (missing, or it returned garbage)."""


class ArtefactError(TubeMPCError, ValueError):
    """A design artefact is missing, corrupt, or does not match the expected hash/version."""


class MessageError(TubeMPCError, ValueError):
    """A wire message failed validation. ``field`` names the offending field."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message if field is None else f"{field}: {message}")
        self.field = field


class ScenarioError(TubeMPCError, ValueError):
    """A scenario or configuration file is invalid. ``field`` names the offending field."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message if field is None else f"{field}: {message}")
        self.field = field


class SystemFileError(ScenarioError):
    """A system file (or ``module:function``) is invalid. ``field`` names the offending field."""


class RecordingError(TubeMPCError, OSError):
    """An MCAP recording cannot be read or written."""


NO_RESTART: tuple[type[TubeMPCError], ...] = (
    DesignError,
    ScenarioError,
    DimensionError,
    EmptySetError,
    UnboundedSetError,
)
"""The errors that a restart does not cure: what a service was given cannot work (an
infeasible or inaccurate design, a bad scenario or system file, sets that do not fit). A
service that stops on one exits with ``EXIT_NO_RESTART`` (``services.common``)."""


def cures_by_restart(err: BaseException) -> bool:
    """May running the same thing again succeed? False for :data:`NO_RESTART`'s errors."""
    return not isinstance(err, NO_RESTART)
