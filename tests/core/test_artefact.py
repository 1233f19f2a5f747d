"""Tests of tubempc.artefact: the design problem, its hash, compute/save/load."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from tubempc.artefact import (
    ARTEFACT_VERSION,
    DesignArtefact,
    DesignProblem,
    compute_design,
    from_bytes,
    load,
    save,
    to_bytes,
)
from tubempc.design import lyapunov_lmi
from tubempc.errors import ArtefactError, DesignError, DimensionError
from tubempc.sets import Polytope

TS, WHEELBASE, SLIP = 0.35, 0.5, 0.1
GAMMA = [(vr, vl) for vr in (0.1, 1.4) for vl in (0.1, 1.4)]


def robot_A(vr, vl):
    eps = TS * ((1 - SLIP) * vr - (1 - SLIP) * vl) / WHEELBASE
    rho = TS * (vr + vl) / 2
    return np.array([[1.0, eps, 0.0], [-eps, 1.0, rho], [0.0, 0.0, 1.0]])


def robot_U(slip):
    c, h = 2 * (1 - slip), WHEELBASE / 2
    rows, off = [], []
    for vr, vl in GAMMA:
        rows += [[-1, -h], [1, h], [-1, h], [1, -h]]
        off += [c - vr, c + vr, c - vl, c + vl]
    return Polytope(np.array(rows, dtype=float), np.array(off))


def robot_problem(**over) -> DesignProblem:
    d = np.deg2rad
    kw = dict(
        A_vertices=np.array([robot_A(*g) for g in GAMMA]),
        B=np.array([[TS, 0.0], [0.0, 0.0], [0.0, TS]]),
        Q=np.diag([1.0, 1.0, 1e-4]),
        R=np.eye(2),
        Phi=np.diag([1.0, 1.0, 1e-4]),
        Lambda=np.eye(2),
        X=Polytope.from_box([-0.5, -0.5, -d(20)], [0.5, 0.5, d(20)]),
        W=Polytope.from_box([-0.0035, -0.0035, -d(0.25)], [0.0035, 0.0035, d(0.25)]),
        U=robot_U(SLIP),
        meta={"scenario": "test", "slip": SLIP},
    )
    kw.update(over)
    return DesignProblem(**kw)


@pytest.fixture(scope="module")
def artefact() -> DesignArtefact:
    return compute_design(robot_problem())


def assert_same(a: DesignArtefact, b: DesignArtefact) -> None:
    for name in ("P", "S", "gains", "P_terminal", "gains_terminal"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert np.array_equal(a.Omega.A, b.Omega.A) and np.array_equal(a.Omega.b, b.Omega.b)
    for name in ("A_vertices", "B", "Q", "R", "Phi", "Lambda"):
        assert np.array_equal(getattr(a.problem, name), getattr(b.problem, name)), name
    for name in ("X", "W", "U"):
        assert np.array_equal(getattr(a.problem, name).A, getattr(b.problem, name).A)
        assert np.array_equal(getattr(a.problem, name).b, getattr(b.problem, name).b)
    assert a.problem.meta == b.problem.meta
    for name in ("schema_version", "rpi_status", "rpi_iterations", "problem_hash", "content_hash"):
        assert getattr(a, name) == getattr(b, name), name
    assert a.created_utc == b.created_utc


# --------------------------------------------------------------------------- compute


def test_compute_design(artefact):
    a = artefact
    assert a.schema_version == ARTEFACT_VERSION
    assert a.rpi_status == "converged" and a.rpi_iterations >= 1
    assert a.gains.shape == (4, 2, 3) and a.gains_terminal.shape == (4, 2, 3)
    assert not a.Omega.is_empty()
    assert a.problem_hash == a.problem.problem_hash()
    assert a.content_hash == a.compute_content_hash()
    # Q = Phi, R = Lambda here: the two LMIs are the same problem.
    np.testing.assert_allclose(a.P, a.P_terminal, rtol=1e-9)
    ref = lyapunov_lmi(a.problem.A_vertices, a.problem.B, a.problem.Q, a.problem.R)
    np.testing.assert_allclose(a.P, ref.P, rtol=1e-9)
    assert a.created_utc.endswith("Z")


def test_compute_design_explicit_gains_and_progress():
    seen = []
    a = compute_design(robot_problem(omega_gains="explicit"), progress=lambda k, f: seen.append(k))
    assert a.rpi_status == "converged"
    assert seen == list(range(a.rpi_iterations + 1))


def test_compute_design_empty_omega_raises():
    # A disturbance as large as the state set: nothing is robustly invariant.
    W = Polytope.from_box([-0.5, -0.5, -0.3], [0.5, 0.5, 0.3])
    with pytest.raises(DesignError, match="empty"):
        compute_design(robot_problem(W=W))


def test_compute_design_not_converged_raises():
    with pytest.raises(DesignError, match="did not converge"):
        compute_design(robot_problem(max_iter=1))


# --------------------------------------------------------------------------- hash


def test_problem_hash_stable_and_sensitive():
    p = robot_problem()
    h = p.problem_hash()
    assert len(h) == 64 and int(h, 16) >= 0
    assert robot_problem().problem_hash() == h  # same maths, a new object
    assert robot_problem(meta={"scenario": "other"}).problem_hash() == h  # meta not hashed
    Q = p.Q.copy()
    Q[2, 2] = np.nextafter(Q[2, 2], 1.0)  # one ulp
    assert robot_problem(Q=Q).problem_hash() != h
    assert robot_problem(omega_gains="explicit").problem_hash() != h
    assert robot_problem(max_iter=51).problem_hash() != h
    assert robot_problem(U=robot_U(0.2)).problem_hash() != h


def test_problem_is_frozen_and_copies_inputs():
    Q = np.diag([1.0, 1.0, 1e-4])
    meta = {"scenario": "a"}
    p = robot_problem(Q=Q, meta=meta)
    Q[0, 0] = 5.0
    meta["scenario"] = "b"
    assert p.Q[0, 0] == 1.0 and p.meta == {"scenario": "a"}
    with pytest.raises(AttributeError):
        p.Q = Q
    with pytest.raises(ValueError):
        p.Q[0, 0] = 2.0


# --------------------------------------------------------------------------- round trip


def test_save_load_round_trip_bit_exact(artefact, tmp_path):
    path = save(artefact, tmp_path / "design.json")
    back = load(path)
    assert_same(artefact, back)
    assert load(path, expected_hash=artefact.problem_hash).content_hash == artefact.content_hash
    # Saving what was loaded gives the same bytes: the serialisation is canonical.
    assert to_bytes(back) == path.read_bytes()
    assert [p.name for p in tmp_path.iterdir()] == ["design.json"]  # no temp file left


def test_methods_and_bytes_round_trip(artefact, tmp_path):
    data = artefact.to_bytes()
    assert data == to_bytes(artefact)
    doc = json.loads(data)
    assert (
        doc["schema_version"] == ARTEFACT_VERSION and doc["problem"]["meta"]["scenario"] == "test"
    )
    assert_same(artefact, DesignArtefact.from_bytes(data))
    assert_same(artefact, from_bytes(data))
    artefact.save(tmp_path / "a.json")
    artefact.save(tmp_path / "a.json")  # overwrite in place
    assert_same(artefact, DesignArtefact.load(tmp_path / "a.json"))


def test_content_hash_ignores_created_utc(artefact):
    doc = json.loads(to_bytes(artefact))
    doc["created_utc"] = "2000-01-01T00:00:00Z"
    back = from_bytes(json.dumps(doc).encode())
    assert back.content_hash == artefact.content_hash and back.created_utc.startswith("2000")


# --------------------------------------------------------------------------- refused


def _first_number_after(text: str, key: str) -> tuple[int, int]:
    """Span of the first number in the JSON text after ``key``."""
    m = re.compile(r"-?\d+\.\d+(e[-+]?\d+)?").search(text, text.index(key + ":"))
    return m.start(), m.end()


def _edit(artefact, fn) -> bytes:
    doc = json.loads(to_bytes(artefact))
    fn(doc)
    return json.dumps(doc, indent=1).encode()


def _bump_P(doc):
    doc["solution"]["P"][0][0] = np.nextafter(doc["solution"]["P"][0][0], np.inf)


def test_tampered_file_refused(artefact, tmp_path):
    path = save(artefact, tmp_path / "design.json")
    text = path.read_text()
    i, j = _first_number_after(text, '"P_terminal"')
    value = float(text[i:j])
    path.write_text(text[:i] + repr(value * (1 + 1e-12)) + text[j:])  # one number edited
    with pytest.raises(ArtefactError, match="content_hash mismatch"):
        load(path)


@pytest.mark.parametrize(
    "edit, match",
    [
        (_bump_P, "content_hash mismatch"),
        (lambda d: d["problem"]["meta"].update(scenario="x"), "content_hash mismatch"),
        (lambda d: d["solution"].update(rpi_iterations=99), "content_hash mismatch"),
        (lambda d: d["problem"]["B"][0].__setitem__(0, 0.36), "problem_hash does not match"),
        (lambda d: d.update(schema_version=ARTEFACT_VERSION + 1), "schema_version"),
        (lambda d: d.pop("schema_version"), "schema_version"),
        (lambda d: d.update(kind="something else"), "not a design artefact"),
        (lambda d: d.pop("content_hash"), "keys"),
        (lambda d: d["solution"].pop("Omega"), "solution: expected keys"),
        (lambda d: d["solution"].update(P=[[1.0, 2.0]]), "malformed artefact: P"),
        (lambda d: d["problem"].update(B="abc"), "malformed artefact: B"),
        (lambda d: d["problem"]["X"].pop("b"), "problem.X"),
    ],
)
def test_edited_artefact_refused(artefact, edit, match):
    with pytest.raises(ArtefactError, match=match):
        from_bytes(_edit(artefact, edit))


def test_expected_hash_mismatch_refused(artefact):
    with pytest.raises(ArtefactError, match="expected"):
        from_bytes(to_bytes(artefact), expected_hash="0" * 64)


@pytest.mark.parametrize(
    "data",
    [b"", b"{not json", b"\xff\xfe\x00garbage", b"[1, 2, 3]", b'{"kind": 3}', b"NaN",
     b"[" * 3000, b'{"kind": ' + b"[" * 3000, b"1" * 5000],
)
def test_garbage_refused(data, tmp_path):
    with pytest.raises(ArtefactError):
        from_bytes(data)
    path = tmp_path / "g.json"
    path.write_bytes(data)
    with pytest.raises(ArtefactError, match="g.json"):
        load(path)


def test_non_finite_number_refused(artefact):
    text = to_bytes(artefact).decode()
    i, j = _first_number_after(text, '"P"')
    with pytest.raises(ArtefactError, match="non-finite"):
        from_bytes((text[:i] + "NaN" + text[j:]).encode())


def test_missing_file_refused(tmp_path):
    with pytest.raises(ArtefactError, match="cannot read"):
        load(tmp_path / "nope.json")


def test_to_bytes_rejects_other_objects():
    with pytest.raises(ArtefactError):
        to_bytes({"P": 1})


# --------------------------------------------------------------------------- problem validation


@pytest.mark.parametrize(
    "over, match",
    [
        ({"A_vertices": np.eye(3)}, "A_vertices"),
        ({"A_vertices": np.ones((4, 3, 2))}, "A_vertices"),
        ({"B": np.ones((2, 2))}, "B"),
        ({"Q": np.eye(2)}, "Q"),
        ({"Lambda": np.eye(3)}, "Lambda"),
        ({"X": Polytope.from_box([-1], [1])}, "X: expected dimension 3"),
        ({"U": Polytope.from_box([-1] * 3, [1] * 3)}, "U: expected dimension 2"),
        ({"W": "box"}, "W: expected a Polytope"),
        ({"omega_gains": "vertex"}, "omega_gains"),
        ({"max_iter": 0}, "max_iter"),
        ({"max_iter": True}, "max_iter"),
        ({"meta": {"f": object()}}, "meta"),
        ({"meta": ["a"]}, "meta"),
        ({"R": np.full((2, 2), np.inf)}, "R"),
    ],
)
def test_design_problem_bad_input(over, match):
    with pytest.raises(DimensionError, match=match):
        robot_problem(**over)


# --------------------------------------------------------------------------- solver options


def lpv_problem(**over) -> DesignProblem:
    A = np.stack([np.array([[1.0, 0.1], [0.0, 1.0 - 0.1 * th]]) for th in (0.1, 10.0)])
    kw = dict(
        A_vertices=A,
        B=np.array([[0.0], [0.0787]]),
        Q=np.eye(2),
        R=np.eye(1),
        Phi=np.eye(2),
        Lambda=np.eye(1),
        X=Polytope.from_box([-3, -5], [3, 5]),
        W=Polytope.from_box([-0.01, -0.01], [0.01, 0.01]),
        U=Polytope.from_box([-2], [2]),
    )
    kw.update(over)
    return DesignProblem(**kw)


def test_badly_scaled_problem_designs_with_the_defaults():
    a = compute_design(lpv_problem())
    assert a.rpi_status == "converged"
    assert np.trace(a.P) == pytest.approx(218.46, rel=1e-3)


def test_solver_options_reach_the_lmi_and_stay_out_of_the_hash():
    p = lpv_problem(scaling="none", solver="CLARABEL")
    with pytest.raises(DesignError, match="solved only inaccurately"):
        compute_design(p)
    assert p.problem_hash() == lpv_problem().problem_hash()
    # written only when not the default, and read back
    assert "scaling" in p.to_json() and "scaling" not in lpv_problem().to_json()
    q = DesignProblem.from_json(p.to_json())
    assert (q.scaling, q.solver, q.verify_tol) == ("none", "CLARABEL", 1e-6)


@pytest.mark.parametrize(
    "over, match",
    [
        ({"scaling": "maybe"}, "scaling"),
        ({"verify_tol": 0.0}, "verify_tol"),
        ({"verify_tol": "1e-6"}, "verify_tol"),
        ({"solver": ""}, "solver"),
    ],
)
def test_bad_solver_options_are_named(over, match):
    with pytest.raises(DimensionError, match=match):
        lpv_problem(**over)


def test_the_cache_keeps_designs_of_other_solver_options_apart(tmp_path):
    from tubempc.artefact import cached_design

    loose = lpv_problem(verify_tol=0.5)
    a, hit = cached_design(loose, tmp_path)
    assert not hit and a.problem.verify_tol == 0.5
    b, hit = cached_design(lpv_problem(), tmp_path)  # the defaults: not the loose design
    assert not hit and b.problem.verify_tol == 1e-6
    c, hit = cached_design(lpv_problem(), tmp_path)
    assert hit and c.content_hash == b.content_hash
    assert len(list(tmp_path.glob("design-*.json"))) == 2


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_a_fresh_design_is_the_cached_one_bit_for_bit(tmp_path):
    """The first run of a new system (design computed in process) and every later one (read
    from the cache) give the same numbers: the shipped vehicle's simulations differed by
    2e-15 when only the cached design went through its file."""
    from tubempc.artefact import cached_design
    from tubempc.systems import load_system, simulate_system

    system = load_system("vehicle")
    fresh, hit = cached_design(system.design_problem(), tmp_path)
    assert not hit
    cached, hit = cached_design(system.design_problem(), tmp_path)
    assert hit and fresh.content_hash == cached.content_hash
    np.testing.assert_array_equal(fresh.P, cached.P)
    a = simulate_system(system, design=fresh, seed=0)
    b = simulate_system(system, design=cached, seed=0)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
