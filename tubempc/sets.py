"""Convex polytopes and zonotopes: exact set arithmetic for the tube (24)-(27), (31) and Omega (25).

A :class:`Polytope` is an immutable H-representation ``{x : A x <= b}`` (``A (m, n)``, ``b (m,)``);
a :class:`Zonotope` is ``{c + G s : ||s||_inf <= 1}`` (``c (n,)``, ``G (n, p)``). Everything is in
floating point; "exact" below means exact up to floating-point rounding and the stated tolerances
(about ``1e-9`` in distance), with no outer or inner approximation of the set itself.

Exact operations
----------------
- ``Polytope``: ``support``, ``contains``, ``linear_map`` (any ``M``), ``preimage``,
  ``minkowski_sum``, ``pontryagin_difference``, ``intersect``, ``minimal``, ``vertices``,
  ``equals``, ``is_empty``, ``is_bounded``, ``volume``, ``chebyshev``, ``interior_point``,
  ``from_box``, ``from_vertices``.
- ``Zonotope``: ``support``, ``linear_map``, ``minkowski_sum``, ``contains``, ``to_polytope``,
  ``from_box``. There is deliberately no order reduction (it would be an outer approximation).

Approximate operations
----------------------
None. Tolerances only decide ties: :meth:`Polytope.minimal` drops a row that is redundant up to
``tol`` (so the result may be larger than the input by at most ``tol`` in distance, an outer
approximation at tolerance level), and :meth:`Polytope.contains` accepts points within ``tol``.

How exactness is kept (reference notes, section 8)
--------------------------------------------------
Floating-point double description (pycddlib) can go wrong on sums of many nearly coplanar points,
so no result here is built on a float cdd round trip alone:

- ``from_vertices`` takes the facet *normals* from qhull (``scipy.spatial.ConvexHull``) and then
  sets every offset to the exact support of the input points, ``b_i = max_v a_iᵀ v``; the hull's
  vertices (input points, untouched) are cached, so the support function of a Minkowski sum is
  the exact ``max`` over vertex sums.
- ``minimal`` removes redundant rows with one HiGHS LP per undecided row, after normalising
  rows, merging duplicates, and proving rows essential by witness points (a point that violates
  row ``i`` by more than ``tol`` and satisfies every other row strictly, from ray shooting and
  from qhull's candidate vertices; checked directly, so a wrong candidate cannot fool it). Empty
  sets are detected with a Chebyshev-ball LP and returned as :meth:`Polytope.empty`.
- ``vertices`` uses qhull's halfspace intersection (``scipy.spatial.HalfspaceIntersection``),
  in coordinates where the Chebyshev ball is the unit ball, as the primary method for
  full-dimensional sets, and accepts the result only if it passes a combinatorial check (every
  vertex feasible and on at least ``n`` rows, every row touched by at least ``n`` vertices).
  Float cdd (rows ``[b, -A]``, centred on the Chebyshev centre, each vertex polished on its
  active rows) handles lower-dimensional sets and is the fallback; because cdd merges vertices
  closer than its absolute zero tolerance (about 1e-7 to 1e-8), a thin set found that way is
  rounded (principal axes, widths by LP) and enumerated again with qhull. Measured on the
  robot's reachable sets: qhull vertices give support errors near 1e-16, float cdd on the same
  normalised rows 1e-14 to 1e-10 growing with the horizon, and a naive float cdd round trip
  (points → facets → vertices, unnormalised) centimetres, as the notes report.
- Tolerances are absolute distances (the sets here are metres and radians of order 1e-3 to 1):
  a set thinner than about ``1e-9`` is treated as lower-dimensional. Known limit: a set whose
  width in some direction is positive but below about ``1e-8`` (neither clearly full- nor
  lower-dimensional) can defeat float cdd; :meth:`Polytope.vertices` then raises
  :class:`~tubempc.errors.SolverError` rather than return wrong vertices.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from tubempc._checks import check_array
from tubempc.errors import DimensionError, EmptySetError, SolverError, UnboundedSetError

__all__ = ["Polytope", "Zonotope", "UnboundedSetError"]

#: Distance tolerance for feasibility, redundancy and vertex checks.
TOL = 1e-9
#: HiGHS options: tight feasibility tolerances (the defaults, 1e-7, are too loose for 1e-9 work).
_HIGHS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}
#: Relative singular-value threshold for the affine rank of a point set.
_RANK_RTOL = 1e-10
#: Largest number of generator subsets enumerated by :meth:`Zonotope.to_polytope`.
_MAX_ZONO_SUBSETS = 200_000


# ----------------------------------------------------------------------------------------------
# argument checks


def _as_array(x, name: str, ndim: int) -> np.ndarray:
    """A finite float copy of ``x`` with ``ndim`` axes (:func:`tubempc._checks.check_array`)."""
    return check_array(x, name, (None,) * ndim, copy=True)


def _points(x, n: int, name: str) -> tuple[np.ndarray, bool]:
    """``x`` as a ``(k, n)`` array, and whether it was a single ``(n,)`` vector."""
    try:
        a = np.array(x, dtype=float)
    except (TypeError, ValueError) as e:
        raise DimensionError(f"{name}: not a numeric array") from e
    single = a.ndim == 1
    if single:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != n:
        raise DimensionError(f"{name}: expected shape (k, {n}) or ({n},), got {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        raise DimensionError(f"{name}: contains NaN or inf")
    return a, single


def _matrix(M, name: str, cols: int) -> np.ndarray:
    M = _as_array(M, name, 2)
    if M.shape[1] != cols or M.shape[0] < 1:
        raise DimensionError(f"{name}: expected shape (q, {cols}), got {M.shape}")
    return M


# ----------------------------------------------------------------------------------------------
# numerical helpers


def _linprog(c, A_ub, b_ub, bounds=(None, None), A_eq=None, b_eq=None):
    from scipy.optimize import linprog  # (heavy: scipy's submodules load on first use)

    try:
        return linprog(
            c,
            A_ub=A_ub,
            b_ub=b_ub,
            A_eq=A_eq,
            b_eq=b_eq,
            bounds=bounds,
            method="highs",
            options=_HIGHS,
        )
    except ValueError as e:  # scipy rejects the problem data
        raise SolverError(f"linprog rejected the problem: {e}") from e


def _dedupe_rows(A: np.ndarray, b: np.ndarray, decimals: int = 12):
    """Merge rows with the same unit normal (to ``decimals``), keeping the smallest offset."""
    if A.shape[0] <= 1:
        return A, b
    _, first, inv = np.unique(
        np.round(A, decimals) + 0.0, axis=0, return_index=True, return_inverse=True
    )
    inv = inv.reshape(-1)
    bmin = np.full(first.shape[0], np.inf)
    np.minimum.at(bmin, inv, b)
    order = np.argsort(first)  # keep the rows in their original order
    return A[first[order]], bmin[order]


def _dedupe_points(V: np.ndarray, tol: float) -> np.ndarray:
    """Drop points within ``tol`` (infinity norm) of an earlier one."""
    if V.shape[0] <= 1:
        return V
    from scipy.spatial import cKDTree  # (heavy: scipy's submodules load on first use)

    pairs = cKDTree(V).query_pairs(tol, p=np.inf, output_type="ndarray")
    if pairs.size == 0:
        return V
    keep = np.ones(V.shape[0], dtype=bool)
    for i, j in sorted(map(tuple, pairs)):
        if keep[i]:
            keep[j] = False
    return V[keep]


def _affine_frame(V: np.ndarray):
    """Centre, basis ``U (n, r)`` of the affine hull's directions, and its complement ``N``."""
    m = V.mean(axis=0)
    X = V - m
    if X.shape[0] == 1:
        n = V.shape[1]
        return m, np.zeros((n, 0)), np.eye(n)
    _, s, Vt = np.linalg.svd(X, full_matrices=X.shape[0] < X.shape[1])
    scale = max(s[0] if s.size else 0.0, np.abs(V).max(), 1e-300)
    r = int(np.sum(s > _RANK_RTOL * scale))
    return m, Vt[:r].T, Vt[r:].T


def _hull_full(V: np.ndarray):
    """Facet normals of the hull of full-dimensional ``V (p, n)``, ``n >= 2``, and hull vertex
    indices. Qhull first; float cdd (generators → inequalities) if qhull fails."""
    # (heavy: scipy's submodules load on first use)
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(V)
        A = hull.equations[:, :-1]
        idx = np.asarray(hull.vertices)
    except QhullError:
        A, idx = _cdd_facets(V)
    return A, idx


def _cdd_facets(V: np.ndarray):
    import cdd  # (heavy: pycddlib, only for an exact vertex enumeration)

    mat = cdd.matrix_from_array(
        np.hstack([np.ones((V.shape[0], 1)), V]), rep_type=cdd.RepType.GENERATOR
    )
    H = cdd.copy_inequalities(cdd.polyhedron_from_matrix(mat))
    arr = np.array(H.array, dtype=float).reshape(-1, V.shape[1] + 1)
    rows = [-arr[:, 1:]]
    lin = sorted(H.lin_set)
    if lin:
        rows.append(arr[lin, 1:])
    A = np.vstack(rows)
    A = A[np.linalg.norm(A, axis=1) > 0]
    return A / np.linalg.norm(A, axis=1, keepdims=True), np.arange(V.shape[0])


# ----------------------------------------------------------------------------------------------


class Polytope:
    """Immutable polyhedron ``{x : A x <= b}`` in H-representation.

    Parameters
    ----------
    A : array_like (m, n)
        Constraint normals; ``m = 0`` rows gives the whole space ``R^n``.
    b : array_like (m,)
        Offsets. Both arrays must be finite; they are copied and stored read-only.

    Notes
    -----
    The constructor only checks and copies (no LP). Derived data (the normalised rows, the
    Chebyshev ball, the minimal representation, the vertices) are computed on first use and
    cached on the instance, which is safe because the set never changes.
    """

    __slots__ = ("_A", "_b", "_cache")

    def __init__(self, A, b):
        A = _as_array(A, "A", 2)
        b = _as_array(b, "b", 1)
        if A.shape[1] < 1:
            raise DimensionError(f"A: expected shape (m, n) with n >= 1, got {A.shape}")
        if b.shape[0] != A.shape[0]:
            raise DimensionError(f"b: expected shape ({A.shape[0]},) to match A, got {b.shape}")
        A.setflags(write=False)
        b.setflags(write=False)
        object.__setattr__(self, "_A", A)
        object.__setattr__(self, "_b", b)
        object.__setattr__(self, "_cache", {})

    def __setattr__(self, name, value):
        raise AttributeError("Polytope is immutable")

    def __reduce__(self):
        # pickle through the constructor (worker processes, caches); the cache is rebuilt
        return (type(self), (self._A, self._b))

    # -- constructors ---------------------------------------------------------------------------

    @classmethod
    def from_box(cls, lower, upper) -> Polytope:
        """The box ``{x : lower <= x <= upper}`` (``lower, upper (n,)``). Exact."""
        lo = _as_array(lower, "lower", 1)
        hi = _as_array(upper, "upper", 1)
        if lo.shape != hi.shape or lo.size == 0:
            raise DimensionError(f"upper: expected shape {lo.shape} to match lower, got {hi.shape}")
        if np.any(lo > hi):
            raise EmptySetError("from_box: lower > upper in some coordinate")
        n = lo.size
        P = cls(np.vstack([np.eye(n), -np.eye(n)]), np.concatenate([hi, -lo]))
        P._cache.update(bounded=True, empty=False, normalised=(P.A, P.b))
        if n <= 12:
            corners = np.array(list(itertools.product(*zip(lo, hi))), dtype=float)
            P._cache["vertices"] = np.unique(corners, axis=0)
        return P

    @classmethod
    def empty(cls, n: int) -> Polytope:
        """The canonical empty polytope of ``R^n``: ``{x : x_1 <= -1, -x_1 <= -1}``. Exact."""
        if int(n) < 1:
            raise DimensionError(f"n: expected a dimension >= 1, got {n}")
        A = np.zeros((2, int(n)))
        A[0, 0], A[1, 0] = 1.0, -1.0
        P = cls(A, np.array([-1.0, -1.0]))
        P._cache.update(
            empty=True, bounded=True, vertices=np.zeros((0, int(n))), minimal=P, normalised=(A, P.b)
        )
        return P

    @classmethod
    def from_vertices(cls, V) -> Polytope:
        """The convex hull of the points ``V (p, n)``. Exact.

        Facet normals come from qhull (float cdd if qhull fails); every offset is then set to the
        exact support of the points, ``b_i = max_v a_iᵀ v``, so all points are inside and every
        facet touches them. Lower-dimensional point sets are handled in their affine hull (SVD),
        with the orthogonal directions as pairs of inequalities; 1-D sets are intervals. The hull
        vertices (input points, untouched) are cached for :meth:`support`.
        """
        V = _as_array(V, "V", 2)
        if V.shape[0] < 1 or V.shape[1] < 1:
            raise DimensionError(f"V: expected shape (p, n) with p, n >= 1, got {V.shape}")
        V = np.unique(V, axis=0)
        n = V.shape[1]
        m, U, N = _affine_frame(V)
        r = U.shape[1]
        if r == n and n >= 2:
            A, idx = _hull_full(V)
        elif r == n:  # n == 1
            A, idx = np.array([[1.0], [-1.0]]), np.array([np.argmax(V[:, 0]), np.argmin(V[:, 0])])
        elif r == 0:
            A, idx = np.vstack([np.eye(n), -np.eye(n)]), np.array([0])
        else:
            Y = (V - m) @ U
            if r == 1:
                Ar, idx = np.array([[1.0], [-1.0]]), np.array([np.argmax(Y), np.argmin(Y)])
            else:
                Ar, idx = _hull_full(Y)
            A = np.vstack([Ar @ U.T, N.T, -N.T])
        A = A / np.linalg.norm(A, axis=1, keepdims=True)
        A, _ = _dedupe_rows(A, np.zeros(A.shape[0]))
        Vh = V[np.unique(idx)]
        b = np.max(A @ Vh.T, axis=1)
        P = cls(A, b)
        P._cache.update(vertices=Vh, bounded=True, empty=False, normalised=(P.A, P.b))
        if r == n:
            P._cache["minimal"] = P
        return P

    # -- basic attributes -----------------------------------------------------------------------

    @property
    def A(self) -> np.ndarray:
        """Constraint normals ``(m, n)`` (read-only)."""
        return self._A

    @property
    def b(self) -> np.ndarray:
        """Offsets ``(m,)`` (read-only)."""
        return self._b

    @property
    def dim(self) -> int:
        """Dimension ``n`` of the ambient space."""
        return self._A.shape[1]

    def __repr__(self) -> str:
        extra = ""
        if self._cache.get("empty"):
            extra = ", empty"
        elif "vertices" in self._cache:
            extra = f", {self._cache['vertices'].shape[0]} vertices"
        return f"Polytope(dim={self.dim}, rows={self._A.shape[0]}{extra})"

    # -- cached derived data --------------------------------------------------------------------

    def _normalised(self):
        """Rows scaled to unit norm, zero rows dropped (or the canonical empty rows)."""
        c = self._cache
        if "normalised" not in c:
            norms = np.linalg.norm(self._A, axis=1)
            zero = norms <= 1e-14 * max(1.0, float(norms.max(initial=0.0)))
            if np.any(self._b[zero] < -TOL):
                E = Polytope.empty(self.dim)
                c["normalised"] = (E.A, E.b)
                c["empty"] = True
            else:
                keep = ~zero
                A = self._A[keep] / norms[keep, None]
                c["normalised"] = (A, self._b[keep] / norms[keep])
        return c["normalised"]

    def _chebyshev_lp(self):
        """``(centre, radius)`` of the largest ball in the set; radius < 0 means empty."""
        c = self._cache
        if "cheb" not in c:
            A, b = self._normalised()
            n = self.dim
            if A.shape[0] == 0:
                c["cheb"] = (np.zeros(n), math.inf)
                return c["cheb"]
            obj = np.zeros(n + 1)
            obj[-1] = -1.0
            Aub = np.hstack([A, np.ones((A.shape[0], 1))])
            res = _linprog(obj, Aub, b, bounds=[(None, None)] * n + [(None, None)])
            if res.status == 3:  # unbounded radius
                res = _linprog(obj, Aub, b, bounds=[(None, None)] * n + [(None, 1.0)])
                if res.status != 0:
                    raise SolverError(f"Chebyshev LP failed: {res.message}")
                c["cheb"] = (res.x[:n], math.inf)
            elif res.status == 0:
                c["cheb"] = (res.x[:n], float(res.x[-1]))
            else:
                raise SolverError(f"Chebyshev LP failed: {res.message}")
        return c["cheb"]

    # -- predicates -----------------------------------------------------------------------------

    def is_empty(self, tol: float = TOL) -> bool:
        """Whether the set is empty (no point violates every row by less than ``tol``). Exact.

        One LP: the largest ``r`` with ``a_iᵀ x + r <= b_i`` for unit rows; empty iff ``r < -tol``.
        """
        if self._cache.get("empty") is not None and tol == TOL:
            return self._cache["empty"]
        self._normalised()
        if self._cache.get("empty"):
            return True
        empty = self._chebyshev_lp()[1] < -tol
        if tol == TOL:
            self._cache["empty"] = empty
        return empty

    def is_bounded(self) -> bool:
        """Whether the set is bounded (the empty set is). Exact.

        The recession cone ``{d : A d <= 0}`` is ``{0}`` iff ``rank A = n`` and some ``y >= 1``
        has ``Aᵀ y = 0`` (Stiemke's lemma): one LP.
        """
        c = self._cache
        if "bounded" not in c:
            A, _ = self._normalised()
            n = self.dim
            ok = A.shape[0] > n and np.linalg.matrix_rank(A) == n
            if ok:
                res = _linprog(
                    np.ones(A.shape[0]),
                    None,
                    None,
                    bounds=(1.0, None),
                    A_eq=A.T,
                    b_eq=np.zeros(n),
                )
                ok = res.status == 0
            c["bounded"] = bool(ok) or self.is_empty()
        return c["bounded"]

    def contains(self, points, tol: float = TOL):
        """Membership of ``points (p, n)`` → ``(p,)`` bool, or ``(n,)`` → bool. Exact.

        A point is inside if it violates no row by more than ``tol`` in distance
        (``a_iᵀ x - b_i <= tol ||a_i||``).
        """
        X, single = _points(points, self.dim, "points")
        A, b = self._normalised()
        if A.shape[0] == 0:
            out = np.ones(X.shape[0], dtype=bool)
        else:
            out = np.all(X @ A.T - b <= tol, axis=1)
        return bool(out[0]) if single else out

    # -- support function -----------------------------------------------------------------------

    def support(self, directions):
        """Support function ``h(d) = max_{x in P} dᵀ x``. Exact.

        ``directions (k, n)`` → ``(k,)``; a single ``(n,)`` direction → float. Vectorised over the
        (cached) vertices for a bounded set; an LP per direction for an unbounded one (``+inf`` in
        unbounded directions). The empty set gives ``-inf``.
        """
        D, single = _points(directions, self.dim, "directions")
        if self.is_empty():
            h = np.full(D.shape[0], -np.inf)
        elif self.is_bounded():
            V = self.vertices()
            h = np.max(D @ V.T, axis=1)
        elif self._normalised()[0].shape[0] == 0:  # the whole space
            h = np.where(np.any(D != 0, axis=1), np.inf, 0.0)
        else:
            A, b = self._normalised()
            h = np.empty(D.shape[0])
            for k, d in enumerate(D):
                res = _linprog(-d, A, b)
                if res.status == 3:
                    h[k] = np.inf
                elif res.status == 0:
                    h[k] = -res.fun
                else:
                    raise SolverError(f"support LP failed: {res.message}")
        return float(h[0]) if single else h

    # -- the Chebyshev ball ---------------------------------------------------------------------

    def chebyshev(self):
        """Chebyshev centre ``(n,)`` and radius (``inf`` if the set holds arbitrarily large
        balls; ``0`` for a lower-dimensional set). Exact. Raises :class:`EmptySetError` if empty."""
        if self.is_empty():
            raise EmptySetError("chebyshev: the set is empty")
        centre, radius = self._chebyshev_lp()
        return centre.copy(), max(radius, 0.0)

    def interior_point(self) -> np.ndarray:
        """The Chebyshev centre ``(n,)``. Exact."""
        return self.chebyshev()[0]

    # -- redundancy removal ---------------------------------------------------------------------

    def minimal(self, tol: float = TOL) -> Polytope:
        """The same set without redundant rows, rows scaled to unit norm. Exact (a row redundant
        up to ``tol`` is dropped).

        Steps: normalise rows, merge duplicate normals (smallest offset), detect emptiness (one
        Chebyshev LP; an empty set gives :meth:`empty`), prove rows essential by witness points
        (ray shooting from the Chebyshev centre; facet centres from qhull's halfspace
        intersection for bounded full-dimensional sets), then one HiGHS LP per undecided row,
        ``max a_iᵀ x`` over the rows still kept plus ``a_iᵀ x <= b_i + 1``; rows found redundant
        are removed at once, so near-duplicates cannot remove each other.
        """
        c = self._cache
        if "minimal" in c and tol == TOL:
            return c["minimal"]
        n = self.dim
        A, b = self._normalised()
        if self.is_empty(tol):
            out = Polytope.empty(n)
        else:
            A, b = _dedupe_rows(A, b)
            Am, bm, V = self._remove_redundant(A, b, tol)
            out = Polytope(Am, bm)
            out._cache["normalised"] = (out.A, out.b)
            if V is not None and _consistent(Am, bm, V, TOL * _scale(bm)):
                out._cache["vertices"] = V
            out._cache["empty"] = False
            out._cache["minimal"] = out
            if "cheb" in c:
                out._cache["cheb"] = c["cheb"]
            if "vertices" in c:
                out._cache["vertices"] = c["vertices"]
            if "vertices" in out._cache:
                out._cache["bounded"] = True
            if "bounded" in c:
                out._cache["bounded"] = c["bounded"]
        if tol == TOL:
            c["minimal"] = out
        return out

    def _remove_redundant(self, A, b, tol):
        """Rows of the (nonempty, normalised, deduplicated) ``A, b`` that are not redundant, and
        the vertices found on the way (qhull, full-dimensional bounded sets) or ``None``."""
        m, n = A.shape
        if m <= 1:
            return A, b, None
        essential = np.zeros(m, dtype=bool)
        centre, radius = self._chebyshev_lp()
        V = None
        if radius > 10 * tol:
            s = b - A @ centre
            for start in range(0, m, 512):
                essential[_first_hits(A[start : start + 512], A, s)] = True
            if n >= 2 and self.is_bounded():
                V = _qhull_vertices(A, b, centre, tol)
                essential |= _witnessed(A, b, V, tol)
        keep = np.ones(m, dtype=bool)
        for i in np.flatnonzero(~essential):
            keep[i] = False
            Ak = np.vstack([A[keep], A[i]])
            bk = np.concatenate([b[keep], [b[i] + 1.0]])
            res = _linprog(-A[i], Ak, bk)
            if res.status == 2:  # empty within tolerance without row i: keep it
                keep[i] = True
            elif res.status != 0:
                raise SolverError(f"redundancy LP failed: {res.message}")
            elif -res.fun > b[i] + tol:
                keep[i] = True
        return A[keep], b[keep], V

    # -- vertices ------------------------------------------------------------------------------

    def vertices(self) -> np.ndarray:
        """Vertices ``(p, n)`` of a bounded polytope (``(0, n)`` if empty). Exact.

        Computed on the minimal, row-normalised representation: qhull's halfspace intersection
        from the Chebyshev centre for a full-dimensional set (checked: every vertex feasible
        within ``tol`` and on ``n`` rows, every row touched by ``n`` vertices); otherwise float
        cdd, vertices polished on their active rows and checked against ``A v <= b + tol``, with
        a rounded qhull pass for thin sets. Duplicates are merged. Raises
        :class:`UnboundedSetError` for an unbounded set. See the module notes.
        """
        c = self._cache
        if "vertices" in c:
            return c["vertices"]
        n = self.dim
        if self.is_empty():
            V = np.zeros((0, n))
        elif not self.is_bounded():
            raise UnboundedSetError("vertices: the set is unbounded")
        else:
            P = self.minimal()
            if "vertices" in P._cache:
                V = P._cache["vertices"]
            else:
                V = _enumerate_vertices(P)
                P._cache["vertices"] = V
        V.setflags(write=False)
        c["vertices"] = V
        return V

    # -- set operations -------------------------------------------------------------------------

    def _check_other(self, other, name: str = "other") -> Polytope:
        if isinstance(other, Zonotope):
            other = other.to_polytope()
        if not isinstance(other, Polytope):
            raise DimensionError(f"{name}: expected a Polytope, got {type(other).__name__}")
        if other.dim != self.dim:
            raise DimensionError(f"{name}: expected dimension {self.dim}, got {other.dim}")
        return other

    def linear_map(self, M) -> Polytope:
        """The image ``{M x : x in P}`` for ``M (q, n)``. Exact for any ``M``.

        A square, well-conditioned ``M`` maps the H-representation, ``{y : A M⁻¹ y <= b}``
        (cached vertices are mapped too); any other ``M`` maps the vertices and takes the hull
        (:meth:`from_vertices`), which needs a bounded set.
        """
        M = _matrix(M, "M", self.dim)
        q = M.shape[0]
        if self.is_empty():
            return Polytope.empty(q)
        if q == self.dim and np.linalg.cond(M) < 1e8:
            A, b = self._normalised()
            out = Polytope(np.linalg.solve(M.T, A.T).T, b)
            if "vertices" in self._cache:
                out._cache["vertices"] = self._cache["vertices"] @ M.T
            if "bounded" in self._cache:
                out._cache["bounded"] = self._cache["bounded"]
            out._cache["empty"] = False
            return out
        if not self.is_bounded():
            if q == self.dim and np.linalg.matrix_rank(M) == q:
                A, b = self._normalised()
                return Polytope(np.linalg.solve(M.T, A.T).T, b)
            raise UnboundedSetError("linear_map: a singular map of an unbounded set")
        return Polytope.from_vertices(self.vertices() @ M.T)

    def preimage(self, M) -> Polytope:
        """The preimage ``{x : M x in P}`` for ``M (n, q)``: ``{x : A M x <= b}``. Exact."""
        M = _as_array(M, "M", 2)
        if M.shape[0] != self.dim or M.shape[1] < 1:
            raise DimensionError(f"M: expected shape ({self.dim}, q), got {M.shape}")
        return Polytope(self._A @ M, self._b)

    def minkowski_sum(self, other) -> Polytope:
        """``P ⊕ Q = {x + y}``. Exact: all pairwise vertex sums and their hull
        (:meth:`from_vertices`, exact offsets). Both sets must be bounded."""
        other = self._check_other(other)
        if self.is_empty() or other.is_empty():
            return Polytope.empty(self.dim)
        if not (self.is_bounded() and other.is_bounded()):
            raise UnboundedSetError("minkowski_sum: both sets must be bounded")
        V, W = self.vertices(), other.vertices()
        return Polytope.from_vertices((V[:, None, :] + W[None, :, :]).reshape(-1, self.dim))

    def pontryagin_difference(self, other) -> Polytope:
        """``P ⊖ Q = {x : x + Q ⊆ P} = {x : a_iᵀ x <= b_i - h_Q(a_i)}``, then :meth:`minimal`.
        Exact. ``P ⊖ ∅`` is the whole space (no rows)."""
        other = self._check_other(other)
        A, b = self._normalised()
        if other.is_empty():
            return Polytope(np.zeros((0, self.dim)), np.zeros(0))
        if A.shape[0] == 0:
            return Polytope(A, b)
        h = other.support(A)
        if np.any(np.isposinf(h)):
            return Polytope.empty(self.dim)
        return Polytope(A, b - h).minimal()

    def intersect(self, other) -> Polytope:
        """``P ∩ Q``: the rows stacked, then :meth:`minimal`. Exact."""
        other = self._check_other(other)
        return Polytope(np.vstack([self._A, other.A]), np.concatenate([self._b, other.b])).minimal()

    def equals(self, other, tol: float = 1e-7) -> bool:
        """Set equality up to ``tol`` in distance. Exact.

        Mutual containment by support functions on the unit rows of both sets:
        ``h_P(a_i) <= b_i + tol`` for every row of ``Q``, and the same with ``P, Q`` swapped.
        """
        other = self._check_other(other)
        e1, e2 = self.is_empty(), other.is_empty()
        if e1 or e2:
            return e1 and e2
        for X, Y in ((self, other), (other, self)):
            A, b = Y._normalised()
            if A.shape[0] and np.any(X.support(A) > b + tol):
                return False
        return True

    def volume(self) -> float:
        """Lebesgue volume (``0`` if empty or lower-dimensional, ``inf`` if unbounded). Exact."""
        if self.is_empty():
            return 0.0
        if not self.is_bounded():
            return math.inf
        if self.chebyshev()[1] <= TOL:
            return 0.0
        V = self.vertices()
        if self.dim == 1:
            return float(V.max() - V.min())
        # (heavy: scipy's submodules load on first use)
        from scipy.spatial import ConvexHull, QhullError

        # in principal axes scaled to unit width, so that thin sets do not upset qhull
        X = V - V.mean(axis=0)
        Y = X @ np.linalg.svd(X, full_matrices=False)[2].T
        w = np.abs(Y).max(axis=0)
        if np.any(w <= TOL):
            return 0.0
        try:
            return float(ConvexHull(Y / w).volume * np.prod(w))
        except QhullError:
            return 0.0


def _first_hits(D: np.ndarray, A: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rows hit first, by a clear margin, by rays ``centre + t d`` (``s = b - A centre > 0``)."""
    G = D @ A.T  # (k, m) rates a_jᵀ d
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(G > 1e-12, s[None, :] / G, np.inf)
    if t.shape[1] < 2:
        return np.flatnonzero(np.isfinite(t[:, 0])[:1])
    order = np.argpartition(t, 1, axis=1)[:, :2]
    t12 = np.take_along_axis(t, order, axis=1)
    first = np.argmin(t12, axis=1)
    t1 = t12[np.arange(t.shape[0]), first]
    t2 = t12[np.arange(t.shape[0]), 1 - first]
    hit = np.isfinite(t1) & (t2 - t1 > 1e-7 * (1.0 + np.abs(t1)))
    return order[np.arange(t.shape[0]), first][hit]


def _scale(b: np.ndarray) -> float:
    return max(1.0, float(np.abs(b).max(initial=0.0)))


def _incidence(A: np.ndarray, b: np.ndarray, V: np.ndarray, tol: float) -> np.ndarray:
    """``(m, p)`` bool: vertex ``j`` lies on row ``i`` within ``tol``."""
    return np.abs(A @ V.T - b[:, None]) <= tol


def _consistent(A: np.ndarray, b: np.ndarray, V: np.ndarray, tol: float) -> bool:
    """Cheap sanity check of vertices of a minimal, full-dimensional ``{A x <= b}``: all feasible,
    every row touched by at least ``n`` of them, every vertex on at least ``n`` rows."""
    n = A.shape[1]
    if V.shape[0] < n + 1 or np.max(V @ A.T - b) > tol:
        return False
    inc = _incidence(A, b, V, 1e3 * tol)
    return bool(np.all(inc.sum(axis=1) >= n) and np.all(inc.sum(axis=0) >= n))


def _witnessed(A: np.ndarray, b: np.ndarray, V: np.ndarray, tol: float) -> np.ndarray:
    """Rows proved essential by a witness point: ``x = m_i + delta a_i`` with ``m_i`` the mean of
    the candidate vertices on row ``i``, violating row ``i`` by more than ``tol`` and satisfying
    every other row strictly. The check is direct, so wrong candidates cannot fool it."""
    m, n = A.shape
    out = np.zeros(m, dtype=bool)
    if V.shape[0] == 0:
        return out
    eta = 1e-13 * _scale(b)
    # a loose incidence tolerance mixes in vertices of nearly coplanar neighbours: try tight first
    for inc_tol in (1e-12, 1e-9, 1e-6):
        inc = _incidence(A, b, V, inc_tol * _scale(b))
        counts = inc.sum(axis=1)
        rows = np.flatnonzero((counts >= n) & ~out)
        for start in range(0, rows.size, 512):
            r = rows[start : start + 512]
            Mi = (inc[r].astype(float) @ V) / counts[r, None]  # (k, n) facet means
            S0 = b[None, :] - Mi @ A.T  # (k, m) slacks at the means
            G = A[r] @ A.T  # (k, m)
            k = np.arange(r.size)
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(G > 1e-12, S0 / G, np.inf)
            ratio[k, r] = np.inf
            delta = np.minimum(0.5 * ratio.min(axis=1), 1.0)
            S0_self = S0[k, r].copy()
            S0[k, r] = np.inf
            ok = (S0.min(axis=1) > eta) & (delta - S0_self > tol)
            out[r[ok]] = True
        if out.all():
            break
    return out


def _enumerate_vertices(P: Polytope) -> np.ndarray:
    """Vertices of the bounded, nonempty, minimal, row-normalised ``P`` (see :meth:`vertices`)."""
    A, b = P.A, P.b
    n = P.dim
    tol = TOL * _scale(b)
    if n == 1:
        hi = np.min(b[A[:, 0] > 0] / A[A[:, 0] > 0, 0])
        lo = np.max(b[A[:, 0] < 0] / A[A[:, 0] < 0, 0])
        return _dedupe_points(np.array([[lo], [hi]]), tol)
    centre, radius = P._chebyshev_lp()
    Vq = None
    if radius > 100 * tol:  # full-dimensional: qhull first
        Vq = _qhull_vertices(A, b, centre, tol)
        if _consistent(A, b, Vq, tol):
            return Vq
    # cdd's zero tests are absolute: work in coordinates centred on the Chebyshev centre
    try:
        V = _polish(centre + _cdd_vertices(A, b - A @ centre), A, b, tol)
    except UnboundedSetError:  # float cdd saw rays in a bounded set: numerically too thin
        V = np.zeros((0, n))
    if Vq is not None and Vq.shape[0]:
        V = np.vstack([V, _polish(Vq, A, b, tol)])
    # thin sets (cdd merges vertices closer than its zero tolerance) or a failed check: round the
    # set and enumerate again with qhull in the rounded coordinates
    Vr, m, extent = _rounded_qhull_vertices(P, V, tol)
    if Vr is not None:
        return Vr
    if m is not None and 0.0 < extent < 1e-2:  # a small lower-dimensional set: cdd at unit scale
        try:
            V = _polish(m + extent * _cdd_vertices(A, (b - A @ m) / extent), A, b, tol)
        except UnboundedSetError:
            pass
    V = _dedupe_points(V, tol)
    if Vq is not None and Vq.shape[0]:  # pool both, keep the hull
        # (heavy: scipy's submodules load on first use)
        from scipy.spatial import ConvexHull, QhullError

        try:
            V = V[ConvexHull(V).vertices]
        except QhullError as e:
            raise SolverError("vertices: qhull and cdd both failed") from e
    if V.shape[0] == 0:
        raise SolverError(
            "vertices: no feasible vertex found for a nonempty set (float cdd fails on sets "
            "thinner than about 1e-8 that are not lower-dimensional)"
        )
    return V


def _rounded_qhull_vertices(P: Polytope, V0: np.ndarray, tol: float):
    """Vertices by qhull after an affine change ``x = m + T y`` that makes ``P`` round: the axes
    are the principal axes of the candidate vertices ``V0``, the widths along them come from LPs.

    Returns ``(V, m, extent)``: ``V`` is ``None`` if ``P`` is lower-dimensional within ``tol`` or
    the result fails its check; ``m`` is the centre of the bounding box along the axes and
    ``extent`` its largest half-width (``m`` is ``None`` if an LP failed)."""
    A, b = P.A, P.b
    n = P.dim
    if V0.shape[0] >= 2:
        X = V0 - V0.mean(axis=0)
        U = np.linalg.svd(X, full_matrices=True)[2].T
    else:
        U = np.eye(n)
    hi = np.empty(n)
    lo = np.empty(n)
    for k in range(n):
        for sign, out in ((1.0, hi), (-1.0, lo)):
            res = _linprog(-sign * U[:, k], A, b)
            if res.status != 0:
                return None, None, 0.0
            out[k] = -sign * res.fun
    w = (hi - lo) / 2.0
    m = U @ ((hi + lo) / 2.0)
    if np.any(w <= tol):
        return None, m, float(w.max())
    T = U * w
    At, bt = A @ T, b - A @ m
    norms = np.linalg.norm(At, axis=1)
    At, bt = At / norms[:, None], bt / norms
    c_r, r_r = Polytope(At, bt)._chebyshev_lp()
    if not r_r > 1e-6:
        return None, m, float(w.max())
    Y = _qhull_vertices(At, bt, c_r, 1e-12)
    if not _consistent(At, bt, Y, 1e-10):
        return None, m, float(w.max())
    V = m + Y @ T.T
    return V[np.max(V @ A.T - b, axis=1) <= tol], m, float(w.max())


def _cdd_vertices(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    import cdd  # (heavy: pycddlib, only for an exact vertex enumeration)

    mat = cdd.matrix_from_array(np.hstack([b[:, None], -A]), rep_type=cdd.RepType.INEQUALITY)
    gen = cdd.copy_generators(cdd.polyhedron_from_matrix(mat))
    arr = np.array(gen.array, dtype=float).reshape(-1, A.shape[1] + 1)
    if gen.lin_set or np.any(arr[:, 0] == 0):
        raise UnboundedSetError("vertices: cdd found rays or lines")
    return arr[:, 1:] / arr[:, :1]


def _qhull_vertices(A: np.ndarray, b: np.ndarray, centre: np.ndarray, tol: float) -> np.ndarray:
    """Vertices of the bounded ``{A x <= b}`` by qhull's halfspace intersection from the interior
    point ``centre``; duplicates (degenerate vertices) merged. ``(0, n)`` if qhull fails."""
    # (heavy: scipy's submodules load on first use)
    from scipy.spatial import HalfspaceIntersection, QhullError

    # centred and scaled so that the Chebyshev ball is the unit ball: qhull sees O(1) numbers
    s = b - A @ centre
    r = float(s.min())
    try:
        hs = HalfspaceIntersection(np.hstack([A, -s[:, None] / r]), np.zeros(A.shape[1]))
    except QhullError:
        return np.zeros((0, A.shape[1]))
    V = hs.intersections
    V = centre + r * V[np.all(np.isfinite(V), axis=1)]
    return _dedupe_points(V, tol)


def _polish(V: np.ndarray, A: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """Refine each candidate vertex on its active rows (least squares); keep feasible ones."""
    n = A.shape[1]
    out = []
    for v in V:
        s = b - A @ v
        act = s <= tol
        if act.sum() >= n:
            Aa = A[act]
            w, *_ = np.linalg.lstsq(Aa, b[act], rcond=None)
            if (
                np.linalg.matrix_rank(Aa) == n
                and np.max(np.abs(w - v)) <= tol
                and np.max(A @ w - b) <= max(np.max(-s), 0.0)
            ):
                v = w
        if np.max(A @ v - b) <= tol:
            out.append(v)
    if not out:
        return np.zeros((0, n))
    return _dedupe_points(np.array(out), tol)


# ----------------------------------------------------------------------------------------------


class Zonotope:
    """Zonotope ``{c + G s : ||s||_inf <= 1}`` with ``center (n,)`` and ``generators (n, p)``.

    Immutable; arrays copied and stored read-only. No order reduction is offered: every
    operation here is exact.
    """

    __slots__ = ("_c", "_G")

    def __init__(self, center, generators):
        c = _as_array(center, "center", 1)
        G = _as_array(generators, "generators", 2)
        if c.size < 1:
            raise DimensionError("center: expected shape (n,) with n >= 1")
        if G.shape[0] != c.size:
            raise DimensionError(
                f"generators: expected shape ({c.size}, p) to match center, got {G.shape}"
            )
        c.setflags(write=False)
        G.setflags(write=False)
        object.__setattr__(self, "_c", c)
        object.__setattr__(self, "_G", G)

    def __setattr__(self, name, value):
        raise AttributeError("Zonotope is immutable")

    @classmethod
    def from_box(cls, lower, upper) -> Zonotope:
        """The box ``[lower, upper]`` (``(n,)`` each): centre and a diagonal generator matrix."""
        lo = _as_array(lower, "lower", 1)
        hi = _as_array(upper, "upper", 1)
        if lo.shape != hi.shape or lo.size == 0:
            raise DimensionError(f"upper: expected shape {lo.shape} to match lower, got {hi.shape}")
        if np.any(lo > hi):
            raise EmptySetError("from_box: lower > upper in some coordinate")
        return cls((lo + hi) / 2.0, np.diag((hi - lo) / 2.0))

    @property
    def center(self) -> np.ndarray:
        """Centre ``(n,)``."""
        return self._c

    @property
    def generators(self) -> np.ndarray:
        """Generators ``(n, p)``."""
        return self._G

    @property
    def dim(self) -> int:
        """Dimension ``n``."""
        return self._c.size

    @property
    def order(self) -> float:
        """Order ``p / n``."""
        return self._G.shape[1] / self.dim

    def __repr__(self) -> str:
        return f"Zonotope(dim={self.dim}, generators={self._G.shape[1]})"

    def support(self, directions):
        """``h(d) = dᵀ c + |dᵀ G| 1``: ``(k, n)`` → ``(k,)``, ``(n,)`` → float. Exact."""
        D, single = _points(directions, self.dim, "directions")
        h = D @ self._c + np.abs(D @ self._G).sum(axis=1)
        return float(h[0]) if single else h

    def linear_map(self, M) -> Zonotope:
        """``{M z}`` = ``Zonotope(M c, M G)`` for ``M (q, n)``. Exact."""
        M = _matrix(M, "M", self.dim)
        return Zonotope(M @ self._c, M @ self._G)

    def minkowski_sum(self, other):
        """``Z ⊕ other``. Exact: a zonotope (generators concatenated) for a zonotope, a
        :class:`Polytope` (:meth:`Polytope.minkowski_sum`) for a polytope."""
        if isinstance(other, Polytope):
            return self.to_polytope().minkowski_sum(other)
        if not isinstance(other, Zonotope):
            raise DimensionError(
                f"other: expected a Zonotope or Polytope, got {type(other).__name__}"
            )
        if other.dim != self.dim:
            raise DimensionError(f"other: expected dimension {self.dim}, got {other.dim}")
        return Zonotope(self._c + other.center, np.hstack([self._G, other.generators]))

    def contains(self, points, tol: float = TOL):
        """Membership of ``points (p, n)`` → ``(p,)`` bool, ``(n,)`` → bool. Exact.

        One LP per point: ``min t`` s.t. ``G s = x - c``, ``|s_j| <= t``; inside iff
        ``t <= 1 + tol``.
        """
        X, single = _points(points, self.dim, "points")
        G = self._G
        p = G.shape[1]
        out = np.empty(X.shape[0], dtype=bool)
        if p == 0:
            out = np.all(np.abs(X - self._c) <= tol, axis=1)
            return bool(out[0]) if single else out
        # variables (s (p,), t); |s_j| <= t as s_j - t <= 0, -s_j - t <= 0
        obj = np.zeros(p + 1)
        obj[-1] = 1.0
        Aub = np.block([[np.eye(p), -np.ones((p, 1))], [-np.eye(p), -np.ones((p, 1))]])
        bub = np.zeros(2 * p)
        Aeq = np.hstack([G, np.zeros((self.dim, 1))])
        for k, x in enumerate(X):
            res = _linprog(obj, Aub, bub, A_eq=Aeq, b_eq=x - self._c)
            if res.status == 2:
                out[k] = False
            elif res.status == 0:
                out[k] = res.fun <= 1.0 + tol
            else:
                raise SolverError(f"zonotope membership LP failed: {res.message}")
        return bool(out[0]) if single else out

    def to_polytope(self) -> Polytope:
        """The same set as a :class:`Polytope`. Exact.

        Full-rank ``G``: the zonotope facet formula, normals ``±a`` orthogonal to each linearly
        independent ``(n-1)``-subset of generators (cross products in 3-D, perpendiculars in 2-D),
        offsets ``h(a)``; the number of subsets ``C(p, n-1)`` is capped at 200 000 (raises
        :class:`SolverError` beyond). Rank-deficient ``G``: the same in the range of ``G`` (SVD),
        lifted with the orthogonal directions as equality pairs. ``n = 1``: an interval.
        """
        n = self.dim
        G = self._G[:, np.linalg.norm(self._G, axis=0) > 0]
        c = self._c
        if G.shape[1] == 0:
            return Polytope.from_vertices(c[None, :])
        U, s, _ = np.linalg.svd(G, full_matrices=True)
        r = int(np.sum(s > _RANK_RTOL * s[0]))
        if r < n:
            Ur, N = U[:, :r], U[:, r:]
            sub = Zonotope(np.zeros(r), Ur.T @ G).to_polytope()
            A = np.vstack([sub.A @ Ur.T, N.T, -N.T])
            b = np.concatenate([sub.b + sub.A @ (Ur.T @ c), N.T @ c, -(N.T @ c)])
            return Polytope(A, b)
        if n == 1:
            A = np.array([[1.0], [-1.0]])
        else:
            A = _zonotope_normals(G)
        P = Polytope(A, self.support(A))
        P._cache.update(normalised=(P.A, P.b), empty=False, bounded=True, minimal=P)
        return P


def _zonotope_normals(G: np.ndarray) -> np.ndarray:
    """Unit facet normals ``±a`` of the full-dimensional zonotope with generators ``G (n, p)``."""
    n = G.shape[0]
    Gu = (G / np.linalg.norm(G, axis=0)).T  # (p, n) unit generators
    # one representative per line: sign such that the first clearly nonzero entry is positive
    first = np.argmax(np.abs(Gu) > 1e-12, axis=1)
    Gu = Gu * np.sign(Gu[np.arange(Gu.shape[0]), first])[:, None]
    Gu, _ = _dedupe_rows(Gu, np.zeros(Gu.shape[0]))
    p = Gu.shape[0]
    if math.comb(p, n - 1) > _MAX_ZONO_SUBSETS:
        raise SolverError(f"to_polytope: C({p}, {n - 1}) generator subsets exceed the cap")
    if n == 2:
        normals = np.stack([-Gu[:, 1], Gu[:, 0]], axis=1)
    else:
        rows = []
        for idx in itertools.combinations(range(p), n - 1):
            _, sv, Vt = np.linalg.svd(Gu[list(idx)], full_matrices=True)
            if sv[-1] > 1e-10:
                rows.append(Vt[-1])
        normals = np.array(rows)
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    A, _ = _dedupe_rows(np.vstack([normals, -normals]), np.zeros(2 * normals.shape[0]))
    return A
