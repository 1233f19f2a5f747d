"""The README's Python examples run as written (with the names they assume defined here)."""

import re
from pathlib import Path

import numpy as np

from tubempc.robot.error import A_matrix, A_vertices, B_matrix
from tubempc.robot.inputs import design_input_set
from tubempc.sets import Polytope

README = Path(__file__).resolve().parents[2] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_the_two_setup_commands_and_ci_runs_the_test_one():
    text = README.read_text()
    assert "bash scripts/demo" in text and "bash scripts/test" in text
    ci = (README.parent / ".ci" / "run").read_text()
    assert "bash scripts/test" in ci


def test_library_example_runs():
    block = python_blocks()[0]
    ns: dict = {}
    exec(compile(block, "README", "exec"), ns)  # prints the max errors of a full run
    assert "result" in ns and ns["result"].e.shape[1] == 3


def test_generic_controller_example_runs():
    block = python_blocks()[1]
    E = np.array([0.5, 0.5, np.deg2rad(20)])
    w = np.array([0.0035, 0.0035, np.deg2rad(0.25)])
    U = design_input_set(slip_range=(0.0, 0.1))
    ns = dict(
        A_vertices=A_vertices(),
        B=B_matrix(0.35),
        Q=np.diag([1, 1, 1e-4]),
        R=np.eye(2),
        Phi=np.diag([1, 1, 1e-4]),
        Lambda=np.eye(2),
        X=Polytope.from_box(-E, E),
        W=Polytope.from_box(-w, w),
        U=U,
        w_lo=-w,
        w_hi=w,
        x=np.array([0.05, -0.02, 0.01]),
        A_seq=A_matrix(np.full(10, 0.8), np.full(10, 0.6), np.array([0.1, 0.1]), 0.35, 0.5),
        hu_seq=np.tile(U.b, (10, 1)),
    )
    exec(compile(block, "README", "exec"), ns)
    assert ns["res"].status == "ok" and ns["res"].qp.ok
    assert U.contains(ns["res"].u)
