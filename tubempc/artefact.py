"""The saved offline design: problem, solution, and their hashes.

A :class:`DesignProblem` holds everything the offline design of section 3.3 depends on
(the vertex matrices, the weights of (17)-(18) and (28), the sets of (25)).
:func:`compute_design` turns it into a :class:`DesignArtefact` (``P``, the vertex gains,
the terminal cost ``P_Upsilon`` and the terminal set ``Omega``), which is saved as a
human-readable JSON file and can be shipped as bytes.

Hashes
------
``problem_hash`` (the cache key) is the SHA-256 of a canonical JSON serialisation of
the fields that change the mathematics: the arrays, the sets, ``omega_gains`` and
``max_iter``. ``meta`` (scenario name, notes) is NOT in it: two scenarios posing the
same problem share one design. The solver's version and tolerances are not in it either.

``content_hash`` is the SHA-256 of the canonical serialisation of the whole artefact
except the ``content_hash`` itself and ``created_utc``: a timestamp is provenance, not
content, so the same design computed twice has the same content hash. ``meta`` IS in
the content hash (it is in the file, and editing it is a change).

Floats are written with Python's ``repr`` (shortest round-trip form), so a save/load
cycle is bit-exact; non-finite numbers are refused.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from tubempc._checks import check_array, loads_finite
from tubempc.design import explicit_vertex_gains, lyapunov_lmi, maximal_rpi, terminal_cost
from tubempc.errors import ArtefactError, DesignError, DimensionError
from tubempc.sets import Polytope

__all__ = [
    "ARTEFACT_VERSION",
    "DesignProblem",
    "DesignArtefact",
    "compute_design",
    "cached_design",
    "default_cache_dir",
    "save",
    "load",
    "to_bytes",
    "from_bytes",
]

ARTEFACT_VERSION = 1
_KIND = "tubempc.design-artefact"
_OMEGA_GAINS = ("lmi", "explicit")
_SCALINGS = ("auto", "none")
_OPTION_DEFAULTS = {"solver": None, "verify_tol": 1e-6, "scaling": "auto"}


# --------------------------------------------------------------------------- helpers


def _array(x, name: str, ndim: int) -> np.ndarray:
    """A read-only, finite, non-empty float copy with ``ndim`` axes."""
    a = check_array(x, name, (None,) * ndim, copy=True, nonempty=True)
    a.setflags(write=False)
    return a


def _expect(a: np.ndarray, name: str, shape: tuple) -> None:
    if a.shape != shape:
        raise DimensionError(f"{name}: expected shape {shape}, got {a.shape}")


def _polytope_json(P: Polytope) -> dict:
    return {"A": np.asarray(P.A, dtype=float).tolist(), "b": np.asarray(P.b, dtype=float).tolist()}


def _polytope_from(d, name: str) -> Polytope:
    if not isinstance(d, dict) or set(d) != {"A", "b"}:
        raise ArtefactError(f"{name}: expected an object with keys 'A' and 'b'")
    return Polytope(np.array(d["A"], dtype=float), np.array(d["b"], dtype=float))


def _canonical(obj) -> bytes:
    """Canonical JSON bytes: sorted keys, no whitespace, repr floats, no NaN/inf."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _sha256(obj) -> str:
    return hashlib.sha256(_canonical(obj)).hexdigest()


def _check_json_meta(meta) -> dict:
    if not isinstance(meta, dict):
        raise DimensionError("meta: expected a dict")
    try:
        # Round-trip through JSON: proves it is JSON-able and takes a deep copy.
        return json.loads(json.dumps(meta, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise DimensionError(f"meta: not JSON-serialisable ({e})") from e


# --------------------------------------------------------------------------- problem


@dataclass(frozen=True, eq=False)
class DesignProblem:
    """Inputs of the offline design (17)-(18), section 3.3 and (25).

    Attributes
    ----------
    A_vertices : ndarray (J, n, n)
        Vertices ``A^j`` of the matrix polytope.
    B : ndarray (n, m)
    Q, R : ndarray (n, n), (m, m)
        Weights of the local-gain LMI (17)-(18).
    Phi, Lambda : ndarray (n, n), (m, m)
        MPC weights of (28); the terminal cost LMI uses them.
    X : Polytope (dim n)
        State constraint set.
    W : Polytope (dim n)
        Additive disturbance set.
    U : Polytope (dim m)
        Input set used for ``Omega`` in (25).
    omega_gains : str
        Vertex gains used in (25): ``"lmi"`` the ``kappa^j`` of the terminal-cost LMI,
        ``"explicit"`` the gain (23) at the vertices with ``P_Upsilon`` and ``Lambda``.
    max_iter : int
        Cap on the iterations of (25).
    meta : dict
        Free JSON-able metadata (scenario name, ...). Not part of :meth:`problem_hash`.
    solver : str or None
        cvxpy solver of both LMIs; None (default): Clarabel, then SCS.
    verify_tol : float
        Relative tolerance of the independent check of (15) (default ``1e-6``).
    scaling : str
        ``"auto"`` (default): the LMIs are conditioned when the problem as given is solved
        only inaccurately (:func:`tubempc.design.lyapunov_lmi`); ``"none"``: as given.

    The solver options are not part of :meth:`problem_hash` (they do not change the
    mathematics) and are written to the JSON only when they differ from the defaults.
    """

    A_vertices: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    Phi: np.ndarray
    Lambda: np.ndarray
    X: Polytope
    W: Polytope
    U: Polytope
    omega_gains: str = "lmi"
    max_iter: int = 50
    meta: dict = field(default_factory=dict)
    solver: str | None = None
    verify_tol: float = 1e-6
    scaling: str = "auto"

    def __post_init__(self):
        A = _array(self.A_vertices, "A_vertices", 3)
        J, n, n2 = A.shape
        if n != n2:
            raise DimensionError(f"A_vertices: expected shape (J, n, n), got {A.shape}")
        B = _array(self.B, "B", 2)
        _expect(B, "B", (n, B.shape[1]))
        m = B.shape[1]
        arrays = {"A_vertices": A, "B": B}
        for name, k in (("Q", n), ("R", m), ("Phi", n), ("Lambda", m)):
            arrays[name] = _array(getattr(self, name), name, 2)
            _expect(arrays[name], name, (k, k))
        for name, k in (("X", n), ("W", n), ("U", m)):
            S = getattr(self, name)
            if not isinstance(S, Polytope):
                raise DimensionError(f"{name}: expected a Polytope, got {type(S).__name__}")
            if S.A.shape[1] != k:
                raise DimensionError(f"{name}: expected dimension {k}, got {S.A.shape[1]}")
        if self.omega_gains not in _OMEGA_GAINS:
            raise DimensionError(f"omega_gains: expected one of {_OMEGA_GAINS}")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, (int, np.integer)):
            raise DimensionError("max_iter: expected an integer")
        if self.max_iter < 1:
            raise DimensionError("max_iter: must be >= 1")
        if self.solver is not None and not (isinstance(self.solver, str) and self.solver):
            raise DimensionError("solver: expected a cvxpy solver name or None")
        if isinstance(self.verify_tol, bool) or not (
            isinstance(self.verify_tol, (int, float)) and 0 < self.verify_tol < 1
        ):
            raise DimensionError("verify_tol: expected a number in (0, 1)")
        if self.scaling not in _SCALINGS:
            raise DimensionError(f"scaling: expected one of {_SCALINGS}, got {self.scaling!r}")
        for name, a in arrays.items():
            object.__setattr__(self, name, a)
        object.__setattr__(self, "max_iter", int(self.max_iter))
        object.__setattr__(self, "verify_tol", float(self.verify_tol))
        object.__setattr__(self, "meta", _check_json_meta(self.meta))

    @property
    def dims(self) -> tuple[int, int, int]:
        """``(J, n, m)``."""
        J, n, _ = self.A_vertices.shape
        return J, n, self.B.shape[1]

    def _maths_json(self) -> dict:
        return {
            "A_vertices": self.A_vertices.tolist(),
            "B": self.B.tolist(),
            "Q": self.Q.tolist(),
            "R": self.R.tolist(),
            "Phi": self.Phi.tolist(),
            "Lambda": self.Lambda.tolist(),
            "X": _polytope_json(self.X),
            "W": _polytope_json(self.W),
            "U": _polytope_json(self.U),
            "omega_gains": self.omega_gains,
            "max_iter": self.max_iter,
        }

    def solver_options(self) -> dict:
        """The keyword arguments of :func:`tubempc.design.lyapunov_lmi` this problem sets."""
        return {"solver": self.solver, "verify_tol": self.verify_tol, "scaling": self.scaling}

    def to_json(self) -> dict:
        """JSON-able dict of all fields (``meta`` included; the solver options only where
        they differ from the defaults, so older files keep their hashes)."""
        opts = {k: v for k, v in self.solver_options().items() if v != _OPTION_DEFAULTS[k]}
        return {**self._maths_json(), "meta": self.meta, **opts}

    @classmethod
    def from_json(cls, d: dict) -> DesignProblem:
        """Inverse of :meth:`to_json`."""
        keys = set(cls.__dataclass_fields__)
        required = keys - set(_OPTION_DEFAULTS)
        if not isinstance(d, dict) or not required <= set(d) or not set(d) <= keys:
            raise ArtefactError(f"problem: expected keys {sorted(required)} (and optionally "
                                f"{sorted(_OPTION_DEFAULTS)})")
        kw = {k: d[k] for k in keys if k in d}
        for k in ("X", "W", "U"):
            kw[k] = _polytope_from(d[k], f"problem.{k}")
        return cls(**kw)

    def problem_hash(self) -> str:
        """SHA-256 (hex) of the canonical serialisation of the maths-relevant fields.

        ``meta`` is excluded (it does not change the design); floats enter exactly
        (``repr``), so any change of any bit of any array changes the hash.
        """
        return _sha256({"kind": "tubempc.design-problem", "v": 1, **self._maths_json()})


# --------------------------------------------------------------------------- artefact


@dataclass(frozen=True, eq=False)
class DesignArtefact:
    """A computed design: problem, solution and hashes.

    Attributes
    ----------
    schema_version : int
        :data:`ARTEFACT_VERSION` when written.
    problem : DesignProblem
    P : ndarray (n, n)
        Lyapunov matrix of (18) for ``(Q, R)``; used by the explicit gain (23) online.
    S : ndarray (n, n)
        ``P^{-1}`` as returned by the LMI.
    gains : ndarray (J, m, n)
        Vertex gains ``kappa^j`` of (18).
    P_terminal : ndarray (n, n)
        Terminal cost ``Upsilon(x) = x^T P_terminal x`` (section 3.3).
    gains_terminal : ndarray (J, m, n)
        Vertex gains of the terminal-cost LMI.
    Omega : Polytope (dim n)
        Maximal robust invariant set of (25).
    rpi_status : str
        Status of (25); :func:`compute_design` only returns ``"converged"``.
    rpi_iterations : int
    problem_hash : str
        :meth:`DesignProblem.problem_hash` of ``problem``.
    content_hash : str
        SHA-256 of everything serialised except itself and ``created_utc``.
    created_utc : str
        ISO 8601 UTC time of the computation (provenance; not hashed).
    """

    schema_version: int
    problem: DesignProblem
    P: np.ndarray
    S: np.ndarray
    gains: np.ndarray
    P_terminal: np.ndarray
    gains_terminal: np.ndarray
    Omega: Polytope
    rpi_status: str
    rpi_iterations: int
    problem_hash: str
    content_hash: str
    created_utc: str

    def __post_init__(self):
        if not isinstance(self.problem, DesignProblem):
            raise DimensionError("problem: expected a DesignProblem")
        J, n, m = self.problem.dims
        for name, shape in (
            ("P", (n, n)),
            ("S", (n, n)),
            ("gains", (J, m, n)),
            ("P_terminal", (n, n)),
            ("gains_terminal", (J, m, n)),
        ):
            a = _array(getattr(self, name), name, len(shape))
            _expect(a, name, shape)
            object.__setattr__(self, name, a)
        if not isinstance(self.Omega, Polytope) or self.Omega.A.shape[1] != n:
            raise DimensionError(f"Omega: expected a Polytope of dimension {n}")

    def _body_json(self) -> dict:
        """Everything hashed by ``content_hash``."""
        return {
            "kind": _KIND,
            "schema_version": self.schema_version,
            "problem_hash": self.problem_hash,
            "problem": self.problem.to_json(),
            "solution": {
                "P": self.P.tolist(),
                "S": self.S.tolist(),
                "gains": self.gains.tolist(),
                "P_terminal": self.P_terminal.tolist(),
                "gains_terminal": self.gains_terminal.tolist(),
                "Omega": _polytope_json(self.Omega),
                "rpi_status": self.rpi_status,
                "rpi_iterations": self.rpi_iterations,
            },
        }

    def compute_content_hash(self) -> str:
        """Recompute the content hash from the fields."""
        return _sha256(self._body_json())

    def to_bytes(self) -> bytes:
        """The JSON file's bytes (UTF-8, indented)."""
        return to_bytes(self)

    @classmethod
    def from_bytes(cls, data: bytes, *, expected_hash: str | None = None) -> DesignArtefact:
        """Inverse of :meth:`to_bytes`; see :func:`from_bytes`."""
        return from_bytes(data, expected_hash=expected_hash)

    def save(self, path) -> None:
        """Write the JSON file atomically; see :func:`save`."""
        save(self, path)

    @classmethod
    def load(cls, path, *, expected_hash: str | None = None) -> DesignArtefact:
        """Read and verify a JSON file; see :func:`load`."""
        return load(path, expected_hash=expected_hash)


def _make_artefact(problem: DesignProblem, created_utc: str, **solution) -> DesignArtefact:
    draft = DesignArtefact(
        schema_version=ARTEFACT_VERSION,
        problem=problem,
        problem_hash=problem.problem_hash(),
        content_hash="",
        created_utc=created_utc,
        **solution,
    )
    # Fields are validated and frozen now; fill in the hash of exactly what is stored.
    object.__setattr__(draft, "content_hash", draft.compute_content_hash())
    return draft


def compute_design(
    problem: DesignProblem, *, progress: Callable[[int, int], None] | None = None
) -> DesignArtefact:
    """Run the offline design: LMI (18), terminal-cost LMI (section 3.3), ``Omega`` (25).

    The gains in (25) are those of the terminal-cost LMI (``omega_gains="lmi"``) or the
    explicit gain (23) at the vertices with ``P_terminal`` and ``Lambda``
    (``"explicit"``): the terminal set must be invariant under the same local law that
    makes ``Upsilon`` decrease. (With the paper's weights ``Q = Phi``, ``R = Lambda`` the
    two LMIs coincide.)

    Parameters
    ----------
    problem : DesignProblem
    progress : callable(iteration, n_facets), optional
        Passed to :func:`tubempc.design.maximal_rpi`.

    Returns
    -------
    DesignArtefact

    Raises
    ------
    DesignInfeasibleError
        An LMI has no solution (with the evidence).
    DesignInaccurateError
        An LMI was solved only inaccurately (with the margin).
    DesignError
        An LMI fails otherwise, or ``Omega`` is empty or did not converge within
        ``max_iter``.
    """
    p = problem
    opts = p.solver_options()
    lmi = lyapunov_lmi(p.A_vertices, p.B, p.Q, p.R, **opts)
    term = terminal_cost(p.A_vertices, p.B, p.Phi, p.Lambda, **opts)
    if p.omega_gains == "lmi":
        k_omega = term.gains
    else:
        k_omega = explicit_vertex_gains(p.A_vertices, p.B, term.P, p.Lambda)
    rpi = maximal_rpi(
        p.A_vertices,
        p.X,
        p.W,
        B=p.B,
        gains=k_omega,
        U=p.U,
        max_iter=p.max_iter,
        progress=progress,
    )
    if rpi.empty:
        raise DesignError(
            f"terminal set Omega (25) is empty (found at iteration {rpi.iterations}); "
            "the input set U or the state set X is too small for the disturbance W"
        )
    if not rpi.converged:
        # The last iterate is only an outer approximation: not invariant, unsafe as (31).
        raise DesignError(f"terminal set Omega (25) did not converge in {p.max_iter} iterations")
    return _make_artefact(
        p,
        datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
        P=lmi.P,
        S=lmi.S,
        gains=lmi.gains,
        P_terminal=term.P,
        gains_terminal=term.gains,
        Omega=rpi.set,
        rpi_status=rpi.status,
        rpi_iterations=rpi.iterations,
    )


def default_cache_dir() -> Path:
    """``$TUBEMPC_CACHE`` or ``~/.cache/tubempc``."""
    env = os.environ.get("TUBEMPC_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "tubempc"


def cached_design(
    problem: DesignProblem,
    cache_dir: str | Path | None = None,
    *,
    use_cache: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[DesignArtefact, bool]:
    """The artefact of ``problem``: from ``cache_dir/design-<problem_hash[:16]>.json`` or
    computed (and saved there). Returns ``(artefact, from_cache)``. Non-default solver options
    add a tag of their own to the file name (a design is reused only for the same options). A
    corrupt or foreign cache entry is recomputed and overwritten; a read-only cache is not an
    error."""
    h = problem.problem_hash()
    opts = problem.solver_options()
    # the solver options are not in the problem hash, but a design made with others (a
    # looser verify_tol, another solver) is not the one asked for: they name their own file
    tag = "" if opts == _OPTION_DEFAULTS else "-" + _sha256(opts)[:8]
    path = Path(cache_dir or default_cache_dir()) / f"design-{h[:16]}{tag}.json"
    if use_cache and path.exists():
        try:
            art = load(path)
            if art.problem_hash == h and art.problem.solver_options() == opts:
                return art, True
        except ArtefactError:
            pass
    # as its file gives it back: a fresh design and a cached one are the same numbers (the
    # file's form normalises what the computation leaves, e.g. P symmetrised on load)
    art = from_bytes(to_bytes(compute_design(problem, progress=progress)))
    if use_cache:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            save(art, path)
        except OSError:
            pass  # the design is in memory
    return art, False


# --------------------------------------------------------------------------- I/O


def to_bytes(artefact: DesignArtefact) -> bytes:
    """Serialise to the JSON bytes of the file (UTF-8, indented, sorted keys)."""
    if not isinstance(artefact, DesignArtefact):
        raise ArtefactError(f"expected a DesignArtefact, got {type(artefact).__name__}")
    doc = {
        **artefact._body_json(),
        "content_hash": artefact.content_hash,
        "created_utc": artefact.created_utc,
    }
    try:
        return (json.dumps(doc, sort_keys=True, indent=1, allow_nan=False) + "\n").encode()
    except ValueError as e:
        raise ArtefactError(f"artefact not serialisable: {e}") from e


def from_bytes(data: bytes, *, expected_hash: str | None = None) -> DesignArtefact:
    """Parse and verify artefact bytes.

    Checks, in order: valid UTF-8 JSON, ``kind``, ``schema_version`` equal to
    :data:`ARTEFACT_VERSION`, structure and shapes, ``problem_hash`` equal to the hash
    recomputed from the problem, ``content_hash`` equal to the recomputed one, and
    (when given) ``expected_hash`` equal to the problem hash (the cache key).

    Raises
    ------
    ArtefactError
        On any failure, with a message saying which check failed (any process may answer a
        query for an artefact: whatever its bytes, nothing else is raised).
    """
    try:
        return _from_bytes(data, expected_hash)
    except ArtefactError:
        raise
    except Exception as e:  # noqa: BLE001 - e.g. RecursionError of a nesting past the parser
        raise ArtefactError(f"malformed artefact: {type(e).__name__}: {e}"[:300]) from e


def _from_bytes(data: bytes, expected_hash: str | None) -> DesignArtefact:
    try:
        doc = loads_finite(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, AttributeError, RecursionError) as e:
        raise ArtefactError(f"not a valid artefact JSON document: {e}") from e
    if not isinstance(doc, dict) or doc.get("kind") != _KIND:
        raise ArtefactError(f"not a design artefact (kind is not {_KIND!r})")
    version = doc.get("schema_version")
    if version != ARTEFACT_VERSION:
        raise ArtefactError(
            f"unsupported artefact schema_version {version!r} (this code reads {ARTEFACT_VERSION})"
        )
    want = {
        "kind",
        "schema_version",
        "problem_hash",
        "problem",
        "solution",
        "content_hash",
        "created_utc",
    }
    if set(doc) != want:
        raise ArtefactError(f"artefact keys {sorted(doc)} differ from {sorted(want)}")
    sol = doc["solution"]
    sol_keys = {"P", "S", "gains", "P_terminal", "gains_terminal", "Omega"}
    sol_keys |= {"rpi_status", "rpi_iterations"}
    if not isinstance(sol, dict) or set(sol) != sol_keys:
        raise ArtefactError(f"solution: expected keys {sorted(sol_keys)}")
    try:
        problem = DesignProblem.from_json(doc["problem"])
        art = DesignArtefact(
            schema_version=version,
            problem=problem,
            P=sol["P"],
            S=sol["S"],
            gains=sol["gains"],
            P_terminal=sol["P_terminal"],
            gains_terminal=sol["gains_terminal"],
            Omega=_polytope_from(sol["Omega"], "solution.Omega"),
            rpi_status=sol["rpi_status"],
            rpi_iterations=sol["rpi_iterations"],
            problem_hash=doc["problem_hash"],
            content_hash=doc["content_hash"],
            created_utc=doc["created_utc"],
        )
    except ArtefactError:
        raise
    except (DimensionError, TypeError, ValueError, KeyError) as e:
        raise ArtefactError(f"malformed artefact: {e}") from e
    if art.problem_hash != problem.problem_hash():
        raise ArtefactError("problem_hash does not match the stored problem")
    recomputed = art.compute_content_hash()
    if art.content_hash != recomputed:
        raise ArtefactError(
            f"content_hash mismatch: stored {str(art.content_hash)[:16]}..., "
            f"recomputed {recomputed[:16]}... (file modified or corrupt)"
        )
    if expected_hash is not None and art.problem_hash != expected_hash:
        raise ArtefactError(
            f"artefact is for problem {art.problem_hash[:16]}..., expected {expected_hash[:16]}..."
        )
    return art


def save(artefact: DesignArtefact, path) -> Path:
    """Write ``artefact`` as JSON to ``path`` atomically (temporary file + ``os.replace``).

    Returns
    -------
    Path
        The path written.
    """
    data = to_bytes(artefact)
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def load(path, *, expected_hash: str | None = None) -> DesignArtefact:
    """Read and verify an artefact file; see :func:`from_bytes` for the checks.

    Raises
    ------
    ArtefactError
        Missing or unreadable file, corrupt JSON, wrong schema version, hash mismatch.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ArtefactError(f"cannot read artefact {path.name!r}: {e.strerror or e}") from e
    try:
        return from_bytes(data, expected_hash=expected_hash)
    except ArtefactError as e:
        raise ArtefactError(f"{path.name}: {e}") from e
