"""Tracking controllers behind one interface (:class:`tubempc.controllers.base.Controller`)."""

from __future__ import annotations

from .base import Command, Controller, Observation, ReferenceWindow
from .lf import LinearFeedbackController
from .robot import OfflineTubeController, OnlineTubeController

__all__ = ["Command", "Controller", "Observation", "ReferenceWindow", "make_controller", "NAMES"]

NAMES = ("online", "offline", "lf")


def make_controller(name: str, scenario, artefact=None, N: int | None = None, **kw) -> Controller:
    """Build controller ``name`` ("online", "offline" or "lf") for ``scenario``.

    The tube MPCs need the design ``artefact`` (:func:`tubempc.sim.design_for`).
    """
    if name == "lf":
        return LinearFeedbackController(scenario.robot, beta=scenario.lf.beta, xi=scenario.lf.xi)
    if name not in ("online", "offline"):
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(NAMES)}")
    if artefact is None:
        raise ValueError(f"the {name} tube MPC needs a design artefact")

    cls = OnlineTubeController if name == "online" else OfflineTubeController
    return cls(scenario, artefact, N, **kw)
