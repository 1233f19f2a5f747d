"""The online tube: adaptive gain (23), reachable sets (24), tightened sets (26), (27), (31).

Everything here is exact and needs no vertex enumeration. The reachable set of the error
system (6) started at ``R_0 = {0}`` is a sum of linear images of ``W``::

    R_i = ⊕_{j<i} Φ_{i,j} W,      Φ_{i,j} = A_cl[i-1] ... A_cl[j+1]   (Φ_{i,i-1} = I)

so its support function is ``h_{R_i}(a) = Σ_j h_W(Φ_{i,j}ᵀ a)``, and the Pontryagin difference
of a polytope ``{x : H x <= h}`` by ``R_i`` is exactly ``{x : H x <= h - h_{R_i}(Hᵀ)}``
(one support value per row). Two representations of ``W`` are supported:

- a **zonotope** (a box is one): ``W = c + G ξ, |ξ|_∞ <= 1``. Then ``R_i`` is the zonotope with
  centre ``c_i`` and generators ``G_i = [A_cl[i-1] G_{i-1}, G]`` and
  ``h_{R_i}(a) = aᵀ c_i + |aᵀ G_i| 1`` — the fast path;
- any **polytope** given by its vertices ``V (q, n)``: ``h_W(d) = max_v vᵀ d``, and the images
  ``V Φ_{i,j}ᵀ`` are stacked per term.

The cost of one tube of horizon N is O(N² n² p) flops for ``p`` generators of ``W``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._checks import check_array
from .errors import DimensionError
from .sets import Polytope

__all__ = [
    "adaptive_gain",
    "gain_operator",
    "TubeW",
    "Tube",
    "reachable_tube",
    "tightened_offsets",
    "batch_offsets",
    "known_error",
    "variation_vertices",
    "offline_tube",
    "offline_error_bound",
]


def gain_operator(B: np.ndarray, P: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The constant factor ``L = -(R + BᵀPB)⁻¹ BᵀP`` of eq. (23), shape ``(m, n)``.

    ``K_k = L A_k``: with ``P`` fixed offline, the adaptive gain is one matrix product online.
    """
    B = np.asarray(B, dtype=float)
    n, m = B.shape
    P = check_array(P, "P", (n, n))
    R = check_array(R, "R", (m, m))
    BtP = B.T @ P
    return -np.linalg.solve(R + BtP @ B, BtP)


def adaptive_gain(A: np.ndarray, B: np.ndarray, P: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Adaptive local gain, eq. (23): ``K_k = -(R + BᵀPB)⁻¹ BᵀP A_k``.

    Parameters
    ----------
    A : (n, n) or (N, n, n) system matrix (or matrices over the horizon).
    B : (n, m) input matrix; P : (n, n) Lyapunov matrix of (18); R : (m, m) input weight.

    Returns
    -------
    (m, n) or (N, m, n) gains. Exact (closed form of the convex problem (19)).
    """
    B = check_array(B, "B", (None, None))
    n = B.shape[0]
    A = np.asarray(A, dtype=float)
    A = check_array(A, "A", (n, n) if A.ndim == 2 else (None, n, n))
    return gain_operator(B, P, R) @ A


@dataclass(frozen=True, slots=True)
class TubeW:
    """The additive uncertainty set ``W`` in the form the tube needs.

    Exactly one of two forms is used:
    ``generators (n, p)`` and ``center (n,)`` for a zonotope (a box: ``G = diag(half-widths)``),
    or ``vertices (q, n)`` for a general polytope.
    """

    center: np.ndarray
    generators: np.ndarray | None = None
    vertices: np.ndarray | None = None

    @property
    def dim(self) -> int:
        return self.center.shape[0]

    @property
    def is_zonotope(self) -> bool:
        return self.generators is not None

    @classmethod
    def box(cls, lower, upper) -> TubeW:
        """A box ``[lower, upper]`` as a zonotope (the fast path)."""
        lo = np.asarray(lower, dtype=float).ravel()
        hi = np.asarray(upper, dtype=float).ravel()
        if lo.shape != hi.shape or np.any(hi < lo) or not np.all(np.isfinite(lo + hi)):
            raise DimensionError(
                "W box: lower and upper must be finite, same shape, lower <= upper"
            )
        half = (hi - lo) / 2.0
        keep = half > 0
        return cls(center=(hi + lo) / 2.0, generators=np.diag(half)[:, keep])

    @classmethod
    def from_polytope(cls, poly) -> TubeW:
        """Any bounded polytope (a :class:`tubempc.sets.Polytope`): the vertex form.

        A polytope that is an axis-aligned box is recognised and given the zonotope form.
        """
        V = np.asarray(poly.vertices(), dtype=float)
        lo, hi = V.min(axis=0), V.max(axis=0)
        # a box iff every corner of the bounding box belongs to the polytope
        corners = np.array(np.meshgrid(*np.stack([lo, hi], axis=1))).reshape(len(lo), -1).T
        if np.all(poly.contains(corners, tol=1e-9 * max(1.0, float(np.abs(V).max())))):
            return cls.box(lo, hi)
        return cls(center=np.zeros(V.shape[1]), vertices=V)

    @classmethod
    def of(cls, W) -> TubeW:
        """``W`` itself if it is a :class:`TubeW`, else :meth:`from_polytope` of the polytope."""
        return W if isinstance(W, cls) else cls.from_polytope(W)

    def support(self, D: np.ndarray) -> np.ndarray:
        """``h_W`` for directions ``D (k, n)`` → ``(k,)``. Exact."""
        if self.is_zonotope:
            return D @ self.center + np.abs(D @ self.generators).sum(axis=1)
        return (D @ self.vertices.T).max(axis=1)


@dataclass(frozen=True, slots=True)
class Tube:
    """The reachable sets ``R_0 = {0}, R_1, ..., R_N`` of (24) over one horizon.

    K : (N, m, n) adaptive gains (23) at steps k..k+N-1.
    A_cl : (N, n, n) closed-loop matrices ``A_{k+i} + B K_{k+i}``.
    centers : (N+1, n) centres of the ``R_i`` (zero when ``W`` is centred).
    generators : zonotope form: (N+1, n, N·p) array, ``R_i`` uses the first ``i·p`` columns.
    images : polytope form: (N+1, N, q, n); ``R_i = Σ_{j<i} conv(images[i, j])``.
    """

    K: np.ndarray
    A_cl: np.ndarray
    centers: np.ndarray
    p: int
    generators: np.ndarray | None = None
    images: np.ndarray | None = None

    @property
    def horizon(self) -> int:
        return self.A_cl.shape[0]

    def support(self, i: int, D: np.ndarray) -> np.ndarray:
        """``h_{R_i}(d)`` for the rows ``d`` of ``D (k, n)`` → ``(k,)``. Exact."""
        D = np.atleast_2d(np.asarray(D, dtype=float))
        base = D @ self.centers[i]
        if i == 0:
            return base
        if self.generators is not None:
            return base + np.abs(D @ self.generators[i, :, : i * self.p]).sum(axis=1)
        # (i, q, n) images; max over vertices, sum over terms
        return base + np.einsum("jqn,kn->jqk", self.images[i, :i], D).max(axis=1).sum(axis=0)


def reachable_tube(A_seq: np.ndarray, B: np.ndarray, L: np.ndarray, W) -> Tube:
    """Gains (23) and reachable sets (24) over a horizon, from ``R_0 = {0}``.

    Parameters
    ----------
    A_seq : (N, n, n) predicted system matrices ``A_{k..k+N-1}`` (Assumption 2.1).
    B : (n, m); L : (m, n) the factor of :func:`gain_operator`; W : the uncertainty set (a
    :class:`TubeW`, or a bounded :class:`~tubempc.sets.Polytope`: :meth:`TubeW.of`).
    """
    W = TubeW.of(W)
    A_seq = np.asarray(A_seq, dtype=float)
    N, n, _ = A_seq.shape
    K = L @ A_seq  # (N, m, n), eq. (23)
    A_cl = B @ K
    A_cl += A_seq  # (N, n, n), eq. (6)
    centers = np.zeros((N + 1, n))
    if np.count_nonzero(W.center):
        for i in range(N):
            centers[i + 1] = A_cl[i] @ centers[i] + W.center
    if W.is_zonotope:
        G = W.generators
        p = G.shape[1]
        gens = _generator_template(N, G)  # W's generators G as block i of row i + 1
        # R_{i+1} = A_cl[i] R_i ⊕ W (eq. (24)): the older blocks are row i mapped by A_cl[i].
        for i in range(1, N):
            np.matmul(A_cl[i], gens[i, :, : i * p], out=gens[i + 1, :, : i * p])
        return Tube(K=K, A_cl=A_cl, centers=centers, p=p, generators=gens)
    V = W.vertices - W.center  # centred vertices; the centre is carried by `centers`
    q = V.shape[0]
    imgs = np.zeros((N + 1, max(N, 1), q, n))
    for i in range(N):
        imgs[i + 1, :i] = imgs[i, :i] @ A_cl[i].T
        imgs[i + 1, i] = V
    return Tube(K=K, A_cl=A_cl, centers=centers, p=q, images=imgs)


_TEMPLATES: dict = {}


def _generator_template(N: int, G: np.ndarray) -> np.ndarray:
    """A fresh ``(N+1, n, max(N·p, 1))`` array, zero except ``G`` in block ``i`` of row ``i+1``
    (the generators W contributes to ``R_{i+1}``); copied from a cache keyed by content."""
    n, p = G.shape
    key = (N, G.shape, G.tobytes())
    t = _TEMPLATES.get(key)
    if t is None:
        t = np.zeros((N + 1, n, max(N * p, 1)))
        if N and p:
            blocks = t[:, :, : N * p].reshape(N + 1, n, N, p)
            blocks[np.arange(1, N + 1), :, np.arange(N), :] = G
        if len(_TEMPLATES) > 64:
            _TEMPLATES.clear()
        _TEMPLATES[key] = t
    return t.copy()


# Row structure of constraint matrices, by content: a matrix whose rows come in ± pairs (a box,
# the robot's input normals) needs |aᵀ G| for one row of each pair only. Small and bounded.
_ROW_CACHE: dict = {}


def _sign_classes(H: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(H_kept, inverse)`` with ``|H a| = |H_kept a|[inverse]`` for every ``a`` when some row of
    ``H`` is exactly ± another; ``None`` when no row can be dropped."""
    key = (H.shape, H.tobytes())
    hit = _ROW_CACHE.get(key, False)
    if hit is not False:
        return hit
    keep, inverse = [], np.empty(H.shape[0], dtype=np.intp)
    for r in range(H.shape[0]):
        for j, q in enumerate(keep):
            if np.array_equal(H[r], -H[q]) or np.array_equal(H[r], H[q]):
                inverse[r] = j
                break
        else:
            inverse[r] = len(keep)
            keep.append(r)
    keep = np.asarray(keep, dtype=np.intp)
    out = None if len(keep) == H.shape[0] else (H[keep].copy(), inverse)
    if len(_ROW_CACHE) > 64:
        _ROW_CACHE.clear()
    _ROW_CACHE[key] = out
    return out


def _abs_row_sums(H: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``|H G| 1`` for ``H (..., r, n)`` and ``G (..., n, c)`` → ``(..., r)``. Exact."""
    M = np.matmul(H, G)
    np.abs(M, out=M)
    return np.add.reduce(M, axis=-1)


def _zonotope_offsets(G, K, centers, H_x, h_x, H_u, h_u, H_f, h_f):
    """(26), (27), (31) from zonotope tubes, for one tube or a leading axis of them.

    G (..., N+1, n, N·p) generators, K (..., N, m, n) gains, centers (..., N+1, n) or None
    (zero), h_u (..., N, r_u). Zero-padded generator columns add nothing, so every stage is one
    batched product; rows that are ± another row (a box, the robot's input normals) are
    computed once (``|aᵀG|`` is the same for both).
    """
    N = K.shape[-3]
    H_x = np.asarray(H_x, dtype=float)
    H_u = np.asarray(H_u, dtype=float)
    H_f = np.asarray(H_f, dtype=float)
    cx, cu = _sign_classes(H_x), _sign_classes(H_u)
    if cx is None:
        hx_t = h_x - _abs_row_sums(H_x, G)
    else:
        hx_t = h_x - _abs_row_sums(cx[0], G)[..., cx[1]]
    hf_t = h_f - _abs_row_sums(H_f, G[..., N, :, :])
    # h_{K_i R_i}(a) = h_{R_i}(K_iᵀ a); ± pairs in H_u stay ± pairs in H_u K_i.
    if cu is None:
        hu_t = h_u - _abs_row_sums(H_u @ K, G[..., :N, :, :])
    else:
        hu_t = h_u - _abs_row_sums(cu[0] @ K, G[..., :N, :, :])[..., cu[1]]
    if centers is not None and np.count_nonzero(centers):
        hx_t -= centers @ H_x.T
        hf_t -= centers[..., N, :] @ H_f.T
        hu_t -= np.einsum("...irn,...in->...ir", H_u @ K, centers[..., :N, :])
    return hx_t, hu_t, hf_t


def tightened_offsets(
    tube: Tube,
    H_x: np.ndarray,
    h_x: np.ndarray,
    H_u: np.ndarray,
    h_u: np.ndarray,
    H_f: np.ndarray,
    h_f: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right-hand sides of the tightened sets (26), (27) and the terminal set (31).

    Parameters
    ----------
    H_x, h_x : (r_x, n), (r_x,) the state set ``X``.
    H_u, h_u : (r_u, m), (N, r_u) the input sets ``U_{k+i}`` (constant rows, offsets per step).
    H_f, h_f : (r_f, n), (r_f,) the terminal set ``Ω``.

    Returns
    -------
    hx_t : (N+1, r_x) with row ``i`` the offsets of ``X̃_i = X ⊖ R_i`` (26), i = 0..N.
    hu_t : (N, r_u) with row ``i`` the offsets of ``Ũ_i = U_i ⊖ K_i R_i`` (27).
    hf_t : (r_f,) the offsets of ``Ω ⊖ R_N`` (31).
    All exact (support functions of the exact reachable sets).
    """
    N = tube.horizon
    if tube.generators is not None:
        return _zonotope_offsets(
            tube.generators, tube.K, tube.centers, H_x, h_x, H_u, h_u, H_f, h_f
        )
    HuK = H_u @ tube.K  # (N, r_u, n): h_{K_i R_i}(a) = h_{R_i}(K_iᵀ a)
    hx_t = np.empty((N + 1, H_x.shape[0]))
    hu_t = np.empty((N, H_u.shape[0]))
    for i in range(N + 1):
        hx_t[i] = h_x - tube.support(i, H_x)
    for i in range(N):
        hu_t[i] = h_u[i] - tube.support(i, HuK[i])
    hf_t = h_f - tube.support(N, H_f)
    return hx_t, hu_t, hf_t


def batch_offsets(
    A_seqs: np.ndarray,
    B: np.ndarray,
    L: np.ndarray,
    W,
    H_x: np.ndarray,
    h_x: np.ndarray,
    H_u: np.ndarray,
    h_us: np.ndarray,
    H_f: np.ndarray,
    h_f: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gains (23), tubes (24) and tightened offsets (26), (27), (31) of ``M`` systems at once.

    The same arithmetic as :func:`reachable_tube` + :func:`tightened_offsets`, with a leading
    axis over the systems (a fleet of robots sharing ``B``, ``P``, ``W`` and the constraint
    rows): every numpy call covers all ``M`` tubes, so the Python cost is paid once per batch,
    not once per robot. Zonotope ``W`` only (the vertex form loops over the systems).

    Parameters
    ----------
    A_seqs : (M, N, n, n) system matrices of each system over the horizon.
    h_us : (M, N, r_u) input set offsets of each system.
    The other arguments as in :func:`tightened_offsets` (shared by all systems).

    Returns
    -------
    K : (M, N, m, n) gains; A_cl : (M, N, n, n);
    hx_t : (M, N+1, r_x); hu_t : (M, N, r_u); hf_t : (M, r_f) — exact, as for one system.
    """
    W = TubeW.of(W)
    A_seqs = np.asarray(A_seqs, dtype=float)
    h_us = np.asarray(h_us, dtype=float)
    M, N, n, _ = A_seqs.shape
    if not W.is_zonotope:
        outs = [
            tightened_offsets(reachable_tube(A, B, L, W), H_x, h_x, H_u, hu, H_f, h_f)
            for A, hu in zip(A_seqs, h_us)
        ]
        K = L @ A_seqs
        A_cl = A_seqs + B @ K
        return K, A_cl, *(np.stack([o[j] for o in outs]) for j in range(3))
    K = L @ A_seqs  # (M, N, m, n), eq. (23)
    A_cl = B @ K
    A_cl += A_seqs
    G = W.generators
    p = G.shape[1]
    gens = np.empty((M, N + 1, n, max(N * p, 1)))
    gens[:] = _generator_template(N, G)
    for i in range(1, N):  # eq. (24), all systems per stage
        np.matmul(A_cl[:, i], gens[:, i, :, : i * p], out=gens[:, i + 1, :, : i * p])
    centers = None
    if np.count_nonzero(W.center):
        centers = np.zeros((M, N + 1, n))
        for i in range(N):
            centers[:, i + 1] = np.einsum("mab,mb->ma", A_cl[:, i], centers[:, i]) + W.center
    hx_t, hu_t, hf_t = _zonotope_offsets(gens, K, centers, H_x, h_x, H_u, h_us, H_f, h_f)
    return K, A_cl, hx_t, hu_t, hf_t


def known_error(A_cl: np.ndarray, K: np.ndarray, xbar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The known part of the error trajectory from a known error ``x̄_k`` (propagate mode).

    ``x̄_{k+i} = Φ_i x̄_k`` with ``Φ_i = A_cl[i-1] ⋯ A_cl[0]``, and the inputs ``K_{k+i} x̄_{k+i}``
    it calls for: they shift every tightened constraint (see :mod:`tubempc.mpc`). Any leading
    axes are systems of a batch: A_cl (..., N, n, n); K (..., N, m, n); xbar (..., n). Returns
    cx (..., N+1, n), cu (..., N, m).
    """
    N, n = A_cl.shape[-3], A_cl.shape[-1]
    cx = np.empty(xbar.shape[:-1] + (N + 1, n))
    cx[..., 0, :] = xbar
    for i in range(N):
        cx[..., i + 1, :] = (A_cl[..., i, :, :] @ cx[..., i, :, None])[..., 0]
    cu = (K @ cx[..., :N, :, None])[..., 0]
    return cx, cu


def variation_vertices(
    A_vertices: np.ndarray, A_c: np.ndarray, S_vertices: np.ndarray
) -> np.ndarray:
    """Vertices of the system-variation set ``D = conv{(A^j - A_c) x : j, x ∈ vert(S)}``.

    A_vertices (J, n, n); A_c (n, n) the nominal (centre) matrix; S_vertices (s, n) the
    vertices of a set ``S`` bounding the error. Returns (J·s, n) (a superset of the vertices of
    D: the support function of the point set equals that of D exactly).
    """
    dA = np.asarray(A_vertices, float) - np.asarray(A_c, float)  # (J, n, n)
    return np.einsum("jab,sb->jsa", dA, np.asarray(S_vertices, float)).reshape(-1, dA.shape[1])


def offline_tube(
    A_c: np.ndarray,
    B: np.ndarray,
    K: np.ndarray,
    W,
    D_vertices: np.ndarray,
    N: int,
) -> Tube:
    """The offline comparison tube: ``R_{i+1} = (A_c + B K) R_i ⊕ D ⊕ W`` with a fixed ``K``.

    ``D ⊕ W`` enters as the point set of pairwise sums of ``D_vertices (d, n)`` and the vertices
    of ``W`` (their support functions add, so the tube is exact for the set it bounds). ``W``: a
    :class:`TubeW` or a bounded :class:`~tubempc.sets.Polytope`.
    """
    W = TubeW.of(W)
    A_c = np.asarray(A_c, float)
    n = A_c.shape[0]
    if W.is_zonotope:
        signs = (
            np.array(np.meshgrid(*[[-1.0, 1.0]] * W.generators.shape[1]))
            .reshape(W.generators.shape[1], -1)
            .T
        )
        W_pts = W.center + signs @ W.generators.T
    else:
        W_pts = W.vertices
    pts = (np.asarray(D_vertices, float)[:, None, :] + W_pts[None, :, :]).reshape(-1, n)
    combined = TubeW(center=np.zeros(n), vertices=pts)
    # With A_seq = A_c everywhere and L chosen so that L A_c = K, reachable_tube builds
    # exactly this recursion; K is passed through L = K A_c⁺ only when A_c is invertible,
    # so build directly instead.
    A_cl = A_c + np.asarray(B, float) @ np.asarray(K, float)
    q = pts.shape[0]
    imgs = np.zeros((N + 1, max(N, 1), q, n))
    for i in range(N):
        imgs[i + 1, :i] = imgs[i, :i] @ A_cl.T
        imgs[i + 1, i] = combined.vertices
    K_seq = np.broadcast_to(np.asarray(K, float), (N,) + np.shape(K)).copy()
    return Tube(
        K=K_seq,
        A_cl=np.broadcast_to(A_cl, (N, n, n)).copy(),
        centers=np.zeros((N + 1, n)),
        p=q,
        images=imgs,
    )


def offline_error_bound(
    A_vertices: np.ndarray,
    B: np.ndarray,
    K: np.ndarray,
    W,
    N: int,
    start: np.ndarray,
    limit: np.ndarray,
    max_iter: int = 100,
) -> tuple[np.ndarray, bool]:
    """Half-widths ``(n,)`` of the smallest box ``S`` over which the variation set ``D`` of
    :func:`offline_tube` is self-consistent: ``S ← box(∪_{i<=N} R_i(S))`` iterated from
    ``S = box(start)`` (``x̄ ∈ S`` then makes ``(A_k - A_c) x̄ ∈ D(S)``, so the error provably
    stays in ``S`` over the horizon). The gain ``K`` is fixed, ``A_c`` the centre of the
    vertices. Returns ``(half_widths, True)``, or ``(limit, False)`` when the iteration leaves
    the box ``limit`` (no self-consistent bound inside it: the offline tube does not exist)."""
    Av = np.asarray(A_vertices, float)
    A_c = Av.mean(axis=0)
    n = A_c.shape[0]
    half = np.maximum(np.asarray(start, float), 0.0).copy()
    limit = np.asarray(limit, float)
    eye = np.vstack([np.eye(n), -np.eye(n)])
    for _ in range(max_iter):
        S = Polytope.from_box(-half, half)
        tube = offline_tube(A_c, B, K, W, variation_vertices(Av, A_c, S.vertices()), N)
        sup = np.max([tube.support(i, eye) for i in range(N + 1)], axis=0)
        new = np.maximum(sup[:n], sup[n:])
        if np.any(new > limit):
            return limit.copy(), False
        if np.all(new <= half * (1 + 1e-9)):
            return half, True
        half = np.maximum(half, new)
    return half, True
