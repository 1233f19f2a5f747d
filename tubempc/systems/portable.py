"""A system as plain numbers: what a run's announcement carries, so that a controller on
another host and the analysis of a recording need no file of the plant's.

:func:`to_portable` writes every array of a :class:`~tubempc.systems.System` (its schedule and
reference evaluated over the run, no formula, no CSV path, no module) as lists of floats;
:func:`from_portable` rebuilds the same system, bit for bit (floats travel as float64). The
map is JSON-able and fits :data:`tubempc.wire.messages.RunInfo` (``{"system": ...}``): a run of at
most :data:`tubempc.wire.messages.MAX_ARRAY_LEN` steps.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import SystemFileError
from ..sets import Polytope
from .description import Schedule, System

__all__ = ["PORTABLE_VERSION", "to_portable", "from_portable"]

PORTABLE_VERSION = 1

_MATRICES = ("A_terms", "B", "theta_lower", "theta_upper", "Q", "R", "Phi", "Lambda", "x0")
_SETS = ("X", "U", "W")


def _lists(a) -> Any:
    return np.asarray(a, float).tolist()


def to_portable(system: System) -> dict:
    """The system as a JSON-able map of numbers (see the module docstring)."""
    S = system
    out: dict[str, Any] = {
        "portable": PORTABLE_VERSION,
        "name": S.name,
        "Ts": float(S.Ts),
        "A0": None if S.A0 is None else _lists(S.A0),
        "horizon": int(S.horizon),
        "preview": S.preview,
        "steps": int(S.steps),
        "nominal": S.nominal,
        "design_options": dict(S.design_options),
        "description": S.description[:1000],
        "origin": S.origin[:500],
        "parameter_names": list(S.parameter_names),
        "labels": {k: list(getattr(S, k)) for k in _LABELS},
        "schedule": _lists(S.schedule.values),
        "x_ref": None if S.x_ref is None else _lists(S.x_ref.values),
        "u_ref": None if S.u_ref is None else _lists(S.u_ref.values),
    }
    for name in _MATRICES:
        out[name] = _lists(getattr(S, name))
    for name in _SETS:
        P = getattr(S, name)
        out[name] = {"A": _lists(P.A), "b": _lists(P.b)}
    return out


_LABELS = ("state_names", "input_names", "state_units", "input_units", "parameter_units")


def _labels_of(doc: dict) -> dict:
    """The names and units of a portable system (none in one written before they existed)."""
    got = doc.get("labels") or {}
    if not isinstance(got, dict):
        raise SystemFileError("must be a map of lists of strings", field="labels")
    out = {}
    for k in _LABELS:
        v = got.get(k, [])
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise SystemFileError("must be a list of strings", field=f"labels.{k}")
        out[k] = tuple(x[:40] for x in v[:10_000])
    return out


def _array(doc: dict, name: str, ndim: int) -> np.ndarray:
    try:
        a = np.asarray(doc[name], dtype=float)
    except KeyError:
        raise SystemFileError("missing in the portable system", field=name) from None
    except (TypeError, ValueError) as e:
        raise SystemFileError(f"not an array of numbers: {e}", field=name) from None
    if a.ndim != ndim or not np.all(np.isfinite(a)):
        raise SystemFileError(f"expected a finite {ndim}-D array, got shape {a.shape}", field=name)
    return a


def from_portable(doc: dict) -> System:
    """The :class:`System` of a :func:`to_portable` map; :class:`SystemFileError` naming the
    field for anything missing or malformed (the map may come from any process)."""
    if not isinstance(doc, dict) or doc.get("portable") != PORTABLE_VERSION:
        raise SystemFileError(
            f"not a portable system (version {PORTABLE_VERSION})", field="portable"
        )
    try:
        sets = {}
        for name in _SETS:
            d = doc.get(name)
            if not isinstance(d, dict):
                raise SystemFileError("expected {A, b}", field=name)
            sets[name] = Polytope(_array(d, "A", 2), _array(d, "b", 1))
        A0 = None if doc.get("A0") is None else _array(doc, "A0", 2)
        x_ref = None if doc.get("x_ref") is None else Schedule(_array(doc, "x_ref", 2), "run")
        u_ref = None if doc.get("u_ref") is None else Schedule(_array(doc, "u_ref", 2), "run")
        system = System(
            name=str(doc.get("name", "system")),
            Ts=float(doc["Ts"]),
            A0=A0,
            A_terms=_array(doc, "A_terms", 3),
            B=_array(doc, "B", 2),
            theta_lower=_array(doc, "theta_lower", 1),
            theta_upper=_array(doc, "theta_upper", 1),
            Q=_array(doc, "Q", 2),
            R=_array(doc, "R", 2),
            Phi=_array(doc, "Phi", 2),
            Lambda=_array(doc, "Lambda", 2),
            X=sets["X"],
            U=sets["U"],
            W=sets["W"],
            horizon=int(doc["horizon"]),
            preview=str(doc["preview"]),
            schedule=Schedule(_array(doc, "schedule", 2), "run"),
            x0=_array(doc, "x0", 1),
            steps=int(doc["steps"]),
            x_ref=x_ref,
            u_ref=u_ref,
            nominal=str(doc.get("nominal", "measured")),
            design_options=dict(doc.get("design_options") or {}),
            description=str(doc.get("description", "")),
            origin=str(doc.get("origin", "")),
            parameter_names=tuple(str(n) for n in doc.get("parameter_names", ())),
            **_labels_of(doc),
        )
        S = system
        for k, count in (("state_names", S.n), ("input_names", S.m), ("state_units", S.n),
                         ("input_units", S.m), ("parameter_units", S.p)):  # fmt: skip
            if getattr(S, k) and len(getattr(S, k)) != count:
                raise SystemFileError(f"must have {count} entries", field=f"labels.{k}")
    except SystemFileError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise SystemFileError(f"malformed portable system: {type(e).__name__}: {e}",
                              field="system") from None
    n, m = system.B.shape
    if system.A_terms.shape[1:] != (n, n) or system.x0.shape != (n,):
        raise SystemFileError(f"A_terms / x0 do not fit B's {n} states", field="A_terms")
    if system.schedule.values.shape[1] != system.A_terms.shape[0]:
        raise SystemFileError("schedule columns do not match the parameters", field="schedule")
    if system.preview not in ("schedule", "hold") or system.nominal not in (
        "measured", "propagate"
    ):
        raise SystemFileError("preview / nominal not known", field="preview")
    return system
