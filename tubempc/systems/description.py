"""A linear time-varying system as the tube MPC needs it: ``x+ = A(theta) x + B u + w``.

The model is either affine in a parameter vector,
``A(theta) = A0 + sum_i theta_i A_i`` with ``theta`` in a box (the design's vertices are the
box's corners), or a convex combination of explicit vertices, ``A(theta) = sum_j theta_j A^j``
with ``theta`` on the simplex (the parameters are the weights). Either way the design
(17)-(18), (25) sees ``conv{A^j}``.

The parameter's future, as the controller predicts it over the horizon:

- ``"schedule"``: the schedule is known (a formula of ``k`` or a CSV column, see
  :mod:`tubempc.systems.file`): ``A_{k+i} = A(theta_{k+i})`` exactly, the paper's Assumption 2.1;
- ``"hold"``: the current measurement is held, ``A_{k+i} = A(theta_k)`` (the paper's slip). The
  guarantee then needs ``W`` to cover ``(A(theta_{k+i}) - A(theta_k)) x`` as well
  (``docs/systems.md``); the plant still draws the true ``theta`` from the schedule.

With a reference ``(x_ref, u_ref)`` the controller regulates the deviation ``x - x_ref``,
``u - u_ref``; ``X`` and ``U`` are then sets of the deviation (the robot's convention: ``E``
bounds the tracking error). Without one, it regulates ``x`` to the origin.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from ..artefact import DesignProblem
from ..sets import Polytope

__all__ = ["System", "Schedule"]


@dataclass(frozen=True, eq=False)
class Schedule:
    """Values over time: ``values (T, d)`` at ``k = 0..T-1``; held at the last beyond ``T``.

    ``source`` says where they came from (formulas or a CSV file), for messages and records.
    """

    values: np.ndarray
    source: str = ""

    def at(self, k) -> np.ndarray:
        """Rows at the steps ``k`` (an int or an array of ints), clipped to ``[0, T-1]``."""
        idx = np.clip(np.asarray(k), 0, len(self.values) - 1)
        return self.values[idx]


@dataclass(frozen=True, eq=False)
class System:
    """A system description (see the module docstring and ``docs/systems.md``).

    Attributes
    ----------
    name : str
    Ts : float
        Sampling time [s] (for time axes and the formulas' ``t = k Ts``).
    A0 : ndarray (n, n) or None
        Constant part of the affine model (None for explicit vertices).
    A_terms : ndarray (p, n, n)
        ``A_i`` of the affine model, or the explicit vertices ``A^j``.
    B : ndarray (n, m)
    theta_lower, theta_upper : ndarray (p,)
        The parameter box (affine), or zeros and ones (explicit vertices).
    Q, R, Phi, Lambda : weights of (17)-(18) and (28).
    X, U, W : Polytope
        State, input and disturbance sets.
    horizon : int
    preview : str
        ``"schedule"`` or ``"hold"``.
    schedule : Schedule
        The true parameter over the run (``(T, p)``).
    x0 : ndarray (n,)
        Initial state of the simulation.
    steps : int
        Default number of simulated steps.
    x_ref, u_ref : Schedule or None
        The reference (both or neither).
    nominal : str
        ``"measured"`` or ``"propagate"`` (:mod:`tubempc.tube_mpc`).
    design_options : dict
        ``solver``, ``verify_tol``, ``scaling``, ``max_iter`` of the design.
    description : str
    origin : str
        Where it was read from (a path or ``module:function``).
    parameter_names : tuple of str
    state_names, input_names, state_units, input_units, parameter_units : tuples of str, the
        file's names and units (empty: ``x1…``, ``u1…`` and no unit; :meth:`labels`)
    doc, base_dir : the validated TOML structure and the folder its relative paths start from
        (empty for a ``System`` built in code).
    """

    from_doc: ClassVar[Callable | None] = None
    """The loader of a system file's structure (:func:`tubempc.systems.file.system_from_dict`,
    which sets it): :meth:`for_run` reads a system's schedule and reference again with it."""

    name: str
    Ts: float
    A0: np.ndarray | None
    A_terms: np.ndarray
    B: np.ndarray
    theta_lower: np.ndarray
    theta_upper: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    Phi: np.ndarray
    Lambda: np.ndarray
    X: Polytope
    U: Polytope
    W: Polytope
    horizon: int
    preview: str
    schedule: Schedule
    x0: np.ndarray
    steps: int
    x_ref: Schedule | None = None
    u_ref: Schedule | None = None
    nominal: str = "measured"
    design_options: dict = field(default_factory=dict)
    description: str = ""
    origin: str = ""
    parameter_names: tuple = ()
    state_names: tuple = ()
    input_names: tuple = ()
    state_units: tuple = ()
    input_units: tuple = ()
    parameter_units: tuple = ()
    doc: dict = field(default_factory=dict)
    base_dir: str = "."

    def labels(self, what: str) -> tuple[str, ...]:
        """The names of the ``"states"``, ``"inputs"`` or ``"parameters"`` with their units
        (``"e_y [m]"``); ``x1…``, ``u1…``, ``theta0…`` where the file names none."""
        names, units, count, stem, start = {
            "states": (self.state_names, self.state_units, self.n, "x", 1),
            "inputs": (self.input_names, self.input_units, self.m, "u", 1),
            "parameters": (self.parameter_names, self.parameter_units, self.p, "theta", 0),
        }[what]
        names = names or tuple(f"{stem}{i + start}" for i in range(count))
        if not units:
            return tuple(names)
        return tuple(f"{nm} [{u}]" for nm, u in zip(names, units))

    def names(self, what: str) -> tuple[str, ...]:
        """The names of the ``"states"`` or ``"inputs"`` alone (``x1…``, ``u1…`` by default)."""
        if what == "states":
            return self.state_names or tuple(f"x{i + 1}" for i in range(self.n))
        return self.input_names or tuple(f"u{i + 1}" for i in range(self.m))

    @property
    def n(self) -> int:
        return self.B.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def p(self) -> int:
        return self.A_terms.shape[0]

    @property
    def affine(self) -> bool:
        return self.A0 is not None

    def A(self, theta) -> np.ndarray:
        """``A(theta)`` for ``theta (..., p)`` → ``(..., n, n)``."""
        theta = np.asarray(theta, dtype=float)
        At = np.tensordot(theta, self.A_terms, axes=([-1], [0]))
        return At + self.A0 if self.affine else At

    def vertices(self) -> np.ndarray:
        """The design's vertex matrices ``(J, n, n)``: the box's corners, or the vertices."""
        if not self.affine:
            return np.array(self.A_terms)
        corners = itertools.product(*zip(self.theta_lower, self.theta_upper))
        V = np.array([self.A(np.array(c)) for c in corners])
        # repeated corners (a parameter whose A_i is zero, a degenerate range) once
        _, first = np.unique(V.reshape(len(V), -1).round(15), axis=0, return_index=True)
        return V[np.sort(first)]

    def design_problem(self) -> DesignProblem:
        """The offline design's inputs (17)-(18), (25); ``meta`` names the system."""
        opts = dict(self.design_options)
        return DesignProblem(
            A_vertices=self.vertices(),
            B=self.B,
            Q=self.Q,
            R=self.R,
            Phi=self.Phi,
            Lambda=self.Lambda,
            X=self.X,
            W=self.W,
            U=self.U,
            max_iter=int(opts.pop("max_iter", 50)),
            meta={"system": self.name},
            **opts,
        )

    def theta_preview(self, k: int, theta_measured: np.ndarray, N: int | None = None):
        """The parameters the controller predicts for ``k..k+N-1`` → ``(N, p)``."""
        N = self.horizon if N is None else int(N)
        if self.preview == "hold":
            return np.repeat(np.asarray(theta_measured, float)[None], N, axis=0)
        return self.schedule.at(np.arange(k, k + N))

    def for_run(self, steps: int | None = None, horizon: int | None = None) -> System:
        """The same system for a run of ``steps`` steps with horizon ``horizon``: its schedule
        and reference are read again from its file's structure for that run, so that they are
        evaluated (and checked, with the horizon's range) over all of it; the other fields are
        this system's. A ``System`` built in code (no ``doc``) holds its schedules' last values
        beyond their end."""
        steps = self.steps if steps is None else int(steps)
        horizon = self.horizon if horizon is None else int(horizon)
        if (steps, horizon) == (self.steps, self.horizon):
            return self
        if not self.doc or System.from_doc is None:
            return dataclasses.replace(self, steps=steps, horizon=horizon)
        system_from_dict = System.from_doc

        doc = {k: dict(v) if isinstance(v, dict) else v for k, v in self.doc.items()}
        doc.setdefault("simulation", {})["steps"] = steps
        doc.setdefault("controller", {})["N"] = horizon
        new = system_from_dict(doc, base_dir=self.base_dir, default_name=self.name,
                               origin=self.origin)
        # only what depends on the run's length comes from the file again
        return dataclasses.replace(self, steps=steps, horizon=horizon, schedule=new.schedule,
                                   x_ref=new.x_ref, u_ref=new.u_ref, doc=new.doc)

    def reference(self, k) -> tuple[np.ndarray, np.ndarray]:
        """``(x_ref, u_ref)`` at the steps ``k`` (zeros without a reference)."""
        k = np.asarray(k)
        if self.x_ref is None:
            return np.zeros(k.shape + (self.n,)), np.zeros(k.shape + (self.m,))
        return self.x_ref.at(k), self.u_ref.at(k)
