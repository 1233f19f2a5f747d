"""The package builds as a user's pip builds it: in an isolated environment, from a copy of
the sources, with no deprecation warning of the build backend (the licence is an SPDX string,
which needs setuptools>=77)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SKIP = shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "runs", "node_modules",
                              "__pycache__", ".pytest_cache", "wheelhouse")  # fmt: skip


@pytest.mark.slow
def test_the_wheel_builds_without_a_deprecation_warning(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=SKIP)
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-v",
         "--disable-pip-version-check", "-w", str(tmp_path / "wheels")],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-3000:]
    lines = [line for line in log.splitlines() if "deprecat" in line.lower()]
    assert not lines, "\n".join(lines)
    (wheel,) = (tmp_path / "wheels").glob("tubempc-*.whl")
    with zipfile.ZipFile(wheel) as z:
        meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        text = z.read(meta).decode()
    assert "License-Expression: MIT" in text
