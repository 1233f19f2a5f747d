"""System files: a TOML description of a linear time-varying system, validated field by field.

Every field is documented in ``docs/systems.md``; an invalid one raises
:class:`tubempc.errors.SystemFileError` whose ``field`` names it (``"sets.W.upper"``). A system a
TOML file cannot hold comes from Python as ``module:function``: the function takes no argument
and returns a :class:`~tubempc.systems.description.System` or a dict of the TOML's structure.
"""

from __future__ import annotations

import csv
import importlib
import math
import sys
from pathlib import Path

import numpy as np
from simpleeval import EvalWithCompoundTypes, InvalidExpression

from ..errors import ScenarioError, SystemFileError
from ..sets import Polytope
from ..toml_files import Section, list_shipped, number, read_toml
from .description import Schedule, System

__all__ = ["load_system", "system_from_dict", "list_systems", "formula_schedule"]

_SECTIONS = {
    "system": ("name", "description", "Ts", "states", "inputs", "state_units", "input_units"),
    "model": ("A0", "A", "vertices", "B"),
    "parameters": ("names", "units", "lower", "upper", "preview", "schedule", "csv", "columns"),
    "weights": ("Q", "R", "Phi", "Lambda"),
    "sets": ("X", "U", "W"),
    "controller": ("N", "nominal"),
    "design": ("solver", "verify_tol", "scaling", "max_iter"),
    "simulation": ("steps", "x0"),
    "reference": ("x", "u", "csv", "x_columns", "u_columns"),
}
_REQUIRED = ("system", "model", "parameters", "weights", "sets")

# What a formula may use: the step k, the time t = k Ts, constants and these functions.
_FUNCTIONS = {
    name: getattr(math, name)
    for name in ("sin", "cos", "tan", "exp", "log", "sqrt", "floor", "ceil", "tanh", "atan")
}
_FUNCTIONS.update(abs=abs, min=min, max=max)


def _err(message: str, field: str) -> SystemFileError:
    return SystemFileError(message, field=field)


def _labels(section, key: str, count: int, what: str) -> tuple[str, ...]:
    """An optional list of ``count`` short strings (names or units), ``()`` when absent."""
    if not section.has(key):
        return ()
    value = section.data[key]
    if (not isinstance(value, list) or len(value) != count
            or not all(isinstance(x, str) and 0 < len(x) <= 40 for x in value)):  # fmt: skip
        raise _err(f"must be a list of {count} strings of 1 to 40 characters (one per {what})",
                   f"{section.name}.{key}")  # fmt: skip
    return tuple(value)


def _section(data: dict, name: str) -> Section:
    try:
        return Section(data.get(name, {}), name, _SECTIONS[name])
    except ScenarioError as e:
        raise _err(e.args[0].split(": ", 1)[1], e.field) from None


def _matrix(value, field: str, rows: int | None, cols: int | None, *, diag_ok=False):
    """A matrix from nested lists (a flat list is its diagonal where ``diag_ok``)."""
    if diag_ok and isinstance(value, list) and value and not isinstance(value[0], list):
        value = np.diag([_number_(v, f"{field}[{i}]") for i, v in enumerate(value)]).tolist()
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise _err("must be a matrix (a list of rows)" + (" or a diagonal" if diag_ok else ""),
                   field)
    widths = {len(r) for r in value}
    if len(widths) != 1:
        raise _err(f"rows of different lengths {sorted(widths)}", field)
    a = np.array([[_number_(v, f"{field}[{i}][{j}]") for j, v in enumerate(r)]
                  for i, r in enumerate(value)])
    if (rows is not None and a.shape[0] != rows) or (cols is not None and a.shape[1] != cols):
        want = f"({rows if rows is not None else '?'}, {cols if cols is not None else '?'})"
        raise _err(f"expected shape {want}, got {a.shape}", field)
    return a


def _number_(value, field: str) -> float:
    try:
        return number(value, field)
    except ScenarioError as e:
        raise _err(e.args[0].split(": ", 1)[1], field) from None


def _vector(value, field: str, n: int | None) -> np.ndarray:
    if not isinstance(value, list) or (n is not None and len(value) != n):
        raise _err(f"must be a list of {n if n is not None else 'some'} numbers, got {value!r}",
                   field)
    return np.array([_number_(v, f"{field}[{i}]") for i, v in enumerate(value)])


def _weight(value, field: str, k: int, *, definite: bool) -> np.ndarray:
    M = _matrix(value, field, k, k, diag_ok=True)
    with np.errstate(over="ignore", invalid="ignore"):
        finite = bool(np.all(np.isfinite(M + M.T)))
    if not finite or np.abs(M).max() > 1e150:
        raise _err("entries too large (keep them below 1e150)", field)
    if np.abs(M - M.T).max() > 1e-12 * max(1.0, np.abs(M).max()):
        raise _err("must be symmetric", field)
    lam = float(np.linalg.eigvalsh((M + M.T) / 2).min())
    if definite and lam <= 0:
        raise _err(f"must be positive definite (min eigenvalue {lam:.3g})", field)
    if lam < -1e-12 * max(1.0, np.abs(M).max()):
        raise _err(f"must be positive semidefinite (min eigenvalue {lam:.3g})", field)
    return (M + M.T) / 2


def _set(value, field: str, dim: int, *, contains_origin: bool) -> Polytope:
    """A box ``{lower, upper}`` or an H-representation ``{A, b}``, bounded and non-empty."""
    if not isinstance(value, dict):
        raise _err("must be a table: {lower = [...], upper = [...]} or {A = [[...]], b = [...]}",
                   field)
    keys = set(value)
    if keys == {"lower", "upper"}:
        lo = _vector(value["lower"], f"{field}.lower", dim)
        hi = _vector(value["upper"], f"{field}.upper", dim)
        bad = np.flatnonzero(hi < lo)
        if bad.size:
            raise _err(f"upper[{bad[0]}] < lower[{bad[0]}]", f"{field}.upper")
        S = Polytope.from_box(lo, hi)
    elif keys == {"A", "b"}:
        A = _matrix(value["A"], f"{field}.A", None, dim)
        b = _vector(value["b"], f"{field}.b", A.shape[0])
        S = Polytope(A, b)
        if S.is_empty():
            raise _err("the set {x : A x <= b} is empty", field)
        if not S.is_bounded():
            raise _err("the set {x : A x <= b} is unbounded", field)
    else:
        raise _err(f"expected keys lower, upper or A, b; got {sorted(keys)}", field)
    if contains_origin and not bool(np.all(S.b > 1e-12 * max(1.0, float(np.abs(S.b).max())))):
        raise _err("must contain the origin in its interior (the equilibrium the controller "
                   "regulates to, with room around it)", field)
    return S


def formula_schedule(formulas, field: str, Ts: float, length: int) -> Schedule:
    """Values of formulas of ``k`` (and ``t = k Ts``) at ``k = 0..length-1``."""
    if not isinstance(formulas, list) or not formulas:
        raise _err("must be a list of formulas (strings or numbers)", field)
    values = np.empty((length, len(formulas)))
    for i, f in enumerate(formulas):
        name = f"{field}[{i}]"
        if isinstance(f, (int, float)) and not isinstance(f, bool):
            values[:, i] = _number_(f, name)
            continue
        if not isinstance(f, str) or not f.strip():
            raise _err(f"must be a formula (a string) or a number, got {f!r}", name)
        ev = EvalWithCompoundTypes(functions=_FUNCTIONS)
        try:
            tree = ev.parse(f)
        except (SyntaxError, InvalidExpression) as e:
            raise _err(f"invalid formula {f!r}: {e}", name) from None
        for k in range(length):
            ev.names = {"k": k, "t": k * Ts, "Ts": Ts, "pi": math.pi, "e": math.e}
            try:
                v = ev.eval(f, previously_parsed=tree)
                v = float(v)
            except (InvalidExpression, ArithmeticError, TypeError, ValueError) as e:
                raise _err(f"formula {f!r} fails at k = {k}: {e}", name) from None
            if not math.isfinite(v):
                raise _err(f"formula {f!r} is not finite at k = {k}", name)
            values[k, i] = v
    return Schedule(values, source="formulas")


def _csv_columns(path: Path, columns, field: str, csv_field: str) -> Schedule:
    """Columns of a CSV file; ``field`` names the columns' key, ``csv_field`` the file's."""
    if not isinstance(columns, list) or not columns or not all(isinstance(c, str) for c in columns):
        raise _err("must be a list of column names", field)
    if not path.is_file():
        raise _err(f"CSV file not found: {path}", csv_field)
    try:
        with path.open(newline="") as fh:
            rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
    except (OSError, UnicodeDecodeError) as e:
        raise _err(f"cannot read CSV file {path}: {e}", csv_field) from None
    if len(rows) < 2:
        raise _err(f"CSV file {path} needs a header row and at least one row of values",
                   csv_field)
    header = [c.strip() for c in rows[0]]
    missing = [c for c in columns if c not in header]
    if missing:
        raise _err(f"column {missing[0]!r} not in {path.name} (it has {', '.join(header)})",
                   field)
    idx = [header.index(c) for c in columns]
    values = np.empty((len(rows) - 1, len(idx)))
    for r, row in enumerate(rows[1:], start=2):
        for j, i in enumerate(idx):
            try:
                v = float(row[i])
            except (IndexError, ValueError):
                raise _err(f"{path.name} line {r}, column {columns[j]!r}: not a number",
                           csv_field) from None
            if not math.isfinite(v):
                raise _err(f"{path.name} line {r}, column {columns[j]!r}: not finite",
                           csv_field)
            values[r - 2, j] = v
    return Schedule(values, source=str(path))


def system_from_dict(data: dict, *, base_dir=".", default_name: str = "system",
                     origin: str = "") -> System:
    """Validate the TOML structure of a system file (``docs/systems.md``)."""
    try:
        return _system_from_dict(data, Path(base_dir), default_name, origin)
    except SystemFileError:
        raise
    except ScenarioError as e:  # a shared field reader's error: the same field, our type
        raise _err(e.args[0].split(": ", 1)[-1], e.field) from None


def _system_from_dict(data: dict, base_dir: Path, default_name: str, origin: str) -> System:
    if not isinstance(data, dict):
        raise _err("must be a table", "system")
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise _err(f"unknown section (allowed: {', '.join(_SECTIONS)})", unknown[0])
    for name in _REQUIRED:
        if name not in data:
            raise _err("missing section", name)
    s_sys = _section(data, "system")
    name = s_sys.string("name", default_name) or default_name
    Ts = _number_(s_sys.data["Ts"], "system.Ts") if s_sys.has("Ts") else None
    if Ts is None:
        raise _err("missing (the sampling time in seconds)", "system.Ts")
    if not Ts > 0:
        raise _err(f"must be > 0, got {Ts!r}", "system.Ts")

    s_mod = _section(data, "model")
    if not s_mod.has("B"):
        raise _err("missing", "model.B")
    B = _matrix(s_mod.data["B"], "model.B", None, None)
    n, m = B.shape
    if s_mod.has("vertices"):
        if s_mod.has("A0") or s_mod.has("A"):
            raise _err("give either vertices or A0 and A, not both", "model.vertices")
        V = s_mod.data["vertices"]
        if not isinstance(V, list) or not V:
            raise _err("must be a list of matrices", "model.vertices")
        A_terms = np.array([_matrix(v, f"model.vertices[{j}]", n, n) for j, v in enumerate(V)])
        A0 = None
    else:
        if not s_mod.has("A0"):
            raise _err("missing (or give model.vertices)", "model.A0")
        A0 = _matrix(s_mod.data["A0"], "model.A0", n, n)
        terms = s_mod.data.get("A", [])
        if not isinstance(terms, list):
            raise _err("must be a list of matrices, one per parameter", "model.A")
        A_terms = np.array([_matrix(a, f"model.A[{i}]", n, n) for i, a in enumerate(terms)])
        if A_terms.size == 0:
            A_terms = np.zeros((0, n, n))
    p = A_terms.shape[0]

    s_par = _section(data, "parameters")
    names = s_par.data.get("names", [f"theta{i}" for i in range(p)])
    if not isinstance(names, list) or len(names) != p or not all(isinstance(x, str) for x in names):
        what = "vertices" if A0 is None else "matrices in model.A"
        raise _err(f"must be a list of {p} names (one per {what})", "parameters.names")
    if A0 is None:
        for key in ("lower", "upper"):
            if s_par.has(key):
                raise _err("not used with model.vertices (the parameters are the convex "
                           "weights of the vertices)", f"parameters.{key}")
        lo, hi = np.zeros(p), np.ones(p)
    else:
        for key in ("lower", "upper"):
            if p and not s_par.has(key):
                raise _err("missing", f"parameters.{key}")
        lo = _vector(s_par.data.get("lower", []), "parameters.lower", p)
        hi = _vector(s_par.data.get("upper", []), "parameters.upper", p)
        bad = np.flatnonzero(hi < lo)
        if bad.size:
            raise _err(f"upper[{bad[0]}] < lower[{bad[0]}]", "parameters.upper")
    preview = s_par.string("preview", "schedule", ("schedule", "hold"))

    s_con = _section(data, "controller")
    N = s_con.integer("N", 10, 1, 500)
    nominal = s_con.string("nominal", "measured", ("measured", "propagate"))
    s_sim = _section(data, "simulation")
    steps = s_sim.integer("steps", 200, 1, 10**6)
    x0 = _vector(s_sim.data["x0"], "simulation.x0", n) if s_sim.has("x0") else np.zeros(n)
    length = steps + N + 1

    if s_par.has("schedule") and s_par.has("csv"):
        raise _err("give either schedule or csv, not both", "parameters.schedule")
    if s_par.has("columns") and not s_par.has("csv"):
        raise _err("only used with parameters.csv", "parameters.columns")
    if s_par.has("csv"):
        path = Path(s_par.string("csv", ""))
        schedule = _csv_columns(base_dir / path, s_par.data.get("columns", names),
                                "parameters.columns", "parameters.csv")
        if schedule.values.shape[1] != p:
            raise _err(f"expected {p} columns", "parameters.columns")
    elif s_par.has("schedule"):
        schedule = formula_schedule(s_par.data["schedule"], "parameters.schedule", Ts, length)
        if schedule.values.shape[1] != p:
            raise _err(f"expected {p} formulas (one per parameter), got "
                       f"{schedule.values.shape[1]}", "parameters.schedule")
    elif p == 0:
        schedule = Schedule(np.zeros((1, 0)), source="none")
    else:
        raise _err("missing: the true parameter over time (a list of formulas of k, or "
                   "csv and columns)", "parameters.schedule")
    vals = schedule.at(np.arange(length))
    if A0 is None:
        if np.any(vals < -1e-12) or np.any(np.abs(vals.sum(axis=1) - 1) > 1e-9):
            k = int(np.flatnonzero((vals < -1e-12).any(axis=1)
                                   | (np.abs(vals.sum(axis=1) - 1) > 1e-9))[0])
            raise _err(f"the vertex weights must be >= 0 and sum to 1; at k = {k} they are "
                       f"{vals[k].tolist()}", "parameters.schedule")
    else:
        out = (vals < lo - 1e-12) | (vals > hi + 1e-12)
        if out.any():
            k, i = (int(v[0]) for v in np.nonzero(out))
            raise _err(f"{names[i]} = {vals[k, i]:.6g} at k = {k} leaves its range "
                       f"[{lo[i]:.6g}, {hi[i]:.6g}] (the design holds only inside it)",
                       "parameters.schedule")

    s_w = _section(data, "weights")
    for key in ("Q", "R"):
        if not s_w.has(key):
            raise _err("missing", f"weights.{key}")
    Q = _weight(s_w.data["Q"], "weights.Q", n, definite=False)
    R = _weight(s_w.data["R"], "weights.R", m, definite=True)
    Phi = _weight(s_w.data["Phi"], "weights.Phi", n, definite=False) if s_w.has("Phi") else Q
    Lam = (_weight(s_w.data["Lambda"], "weights.Lambda", m, definite=True)
           if s_w.has("Lambda") else R)

    s_sets = _section(data, "sets")
    sets = {}
    for key, dim in (("X", n), ("U", m), ("W", n)):
        if not s_sets.has(key):
            raise _err("missing", f"sets.{key}")
        sets[key] = _set(s_sets.data[key], f"sets.{key}", dim, contains_origin=key != "W")

    s_des = _section(data, "design")
    options = {}
    if s_des.has("solver"):
        options["solver"] = s_des.string("solver", None)
        if not options["solver"].strip():
            raise _err("must name a cvxpy solver (e.g. CLARABEL, SCS)", "design.solver")
    if s_des.has("verify_tol"):
        options["verify_tol"] = _number_(s_des.data["verify_tol"], "design.verify_tol")
        if not 0 < options["verify_tol"] < 1:
            raise _err(f"must be in (0, 1), got {options['verify_tol']!r}", "design.verify_tol")
    if s_des.has("scaling"):
        options["scaling"] = s_des.string("scaling", "auto", ("auto", "none"))
    if s_des.has("max_iter"):
        options["max_iter"] = s_des.integer("max_iter", 50, 1, 10_000)

    x_ref = u_ref = None
    if "reference" in data:
        s_ref = _section(data, "reference")
        for a, b in (("csv", "x"), ("csv", "u")):
            if s_ref.has(a) and s_ref.has(b):
                raise _err("give either csv (with x_columns, u_columns) or x and u formulas",
                           f"reference.{b}")
        if s_ref.has("csv"):
            path = base_dir / Path(s_ref.string("csv", ""))
            x_ref = _csv_columns(path, s_ref.data.get("x_columns"), "reference.x_columns",
                                 "reference.csv")
            u_ref = _csv_columns(path, s_ref.data.get("u_columns"), "reference.u_columns",
                                 "reference.csv")
        else:
            for key in ("x", "u"):
                if not s_ref.has(key):
                    raise _err("missing (formulas, one per component), or give csv",
                               f"reference.{key}")
            x_ref = formula_schedule(s_ref.data["x"], "reference.x", Ts, length)
            u_ref = formula_schedule(s_ref.data["u"], "reference.u", Ts, length)
        if x_ref.values.shape[1] != n:
            raise _err(f"expected {n} components", "reference.x")
        if u_ref.values.shape[1] != m:
            raise _err(f"expected {m} components", "reference.u")
        _check_reference(x_ref, u_ref, schedule, A0, A_terms, B, length)

    return System(
        name=name,
        Ts=Ts,
        A0=A0,
        A_terms=A_terms,
        B=B,
        theta_lower=lo,
        theta_upper=hi,
        Q=Q,
        R=R,
        Phi=Phi,
        Lambda=Lam,
        X=sets["X"],
        U=sets["U"],
        W=sets["W"],
        horizon=N,
        preview=preview,
        schedule=schedule,
        x0=x0,
        steps=steps,
        x_ref=x_ref,
        u_ref=u_ref,
        nominal=nominal,
        design_options=options,
        description=s_sys.string("description", "") or "",
        origin=origin,
        parameter_names=tuple(names),
        state_names=_labels(s_sys, "states", n, "state"),
        input_names=_labels(s_sys, "inputs", m, "input"),
        state_units=_labels(s_sys, "state_units", n, "state"),
        input_units=_labels(s_sys, "input_units", m, "input"),
        parameter_units=_labels(s_par, "units", p, "parameter"),
        doc=data,
        base_dir=str(base_dir),
    )


def _check_reference(x_ref, u_ref, schedule, A0, A_terms, B, length) -> None:
    """The reference must be a trajectory of the nominal system:
    ``x_ref(k+1) = A(theta_k) x_ref(k) + B u_ref(k)``."""
    k = np.arange(length - 1)
    th = schedule.at(k)
    A = np.tensordot(th, A_terms, axes=([-1], [0])) + (0 if A0 is None else A0)
    xr, ur, xn = x_ref.at(k), u_ref.at(k), x_ref.at(k + 1)
    pred = np.einsum("kij,kj->ki", A, xr) + ur @ B.T
    err = np.abs(pred - xn).max(axis=1)
    scale = 1e-9 * max(1.0, float(np.abs(xr).max()))
    bad = np.flatnonzero(err > scale)
    if bad.size:
        j = int(bad[0])
        raise _err(f"not a trajectory of the nominal system: x_ref({j + 1}) differs from "
                   f"A(theta_{j}) x_ref({j}) + B u_ref({j}) by {err[j]:.3g}", "reference")


def list_systems() -> list[str]:
    """Names of the systems shipped in ``tubempc/systems``."""
    return list_shipped("systems")


def load_system(spec) -> System:
    """A system: a shipped name (``"lpv2"``), a path to a TOML file, or ``module:function``.

    Raises
    ------
    SystemFileError
        Unknown name, missing or unreadable file, invalid TOML, a failing ``module:function``,
        or any invalid field (``field`` names it).
    """
    if isinstance(spec, System):
        return spec
    text = str(spec)
    if ":" in text and not text.endswith(".toml") and not Path(text).exists():
        return _from_function(text)
    data, base_dir, stem, origin = read_toml(
        spec, "systems", "system", SystemFileError,
        hint=" (or give a path to a .toml file, or module:function)",
    )
    return system_from_dict(data, base_dir=base_dir, default_name=stem, origin=origin)


def _from_function(spec: str) -> System:
    module, _, func = spec.partition(":")
    if not module or not func or not func.isidentifier():
        raise SystemFileError(f"{spec}: expected module:function (e.g. mypackage.plant:describe)")
    # as `python -m` does: a module in the working directory is found
    cwd = str(Path.cwd())
    added = cwd not in sys.path
    if added:
        sys.path.insert(0, cwd)
    try:
        mod = importlib.import_module(module)
    except Exception as e:  # ImportError, or the user's module failing as it is imported
        raise SystemFileError(
            f"{spec}: cannot import module {module!r}: {type(e).__name__}: {e}"
        ) from e
    finally:
        if added:
            sys.path.remove(cwd)
    fn = getattr(mod, func, None)
    if not callable(fn):
        raise SystemFileError(f"{spec}: module {module!r} has no function {func!r}")
    try:
        out = fn()
    except Exception as e:  # the user's code: report, with its cause
        raise SystemFileError(f"{spec}: the function raised {type(e).__name__}: {e}") from e
    if isinstance(out, System):
        return out
    if isinstance(out, dict):
        return system_from_dict(out, base_dir=Path.cwd(), default_name=func, origin=spec)
    raise SystemFileError(f"{spec}: expected a System or a dict, got {type(out).__name__}")


System.from_doc = staticmethod(system_from_dict)  # System.for_run reads a file's structure again
