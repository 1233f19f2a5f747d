"""The ``ros2`` tier's oracles (``scripts/setup-ros2`` makes ``.venv-ros2``): ROS 2's own
rclpy and message packages, asked through ``ros2_oracle.py`` in that environment, and the
message definitions (``.msg``) those packages ship."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from _require import unavailable

__all__ = ["rclpy", "ros2_share", "plain"]

_ROOT = Path(__file__).resolve().parents[1]
_VENV = _ROOT / ".venv-ros2"


def _python() -> Path:
    python = _VENV / "bin" / "python"
    if not (_VENV / ".tubempc-installed").exists():
        unavailable("ROS 2's rclpy is not installed: run bash scripts/setup-ros2")
    return python


def ros2_share() -> Path:
    """The ``share/`` of ROS's message packages: ``<pkg>/msg/<Type>.msg`` and ``.json``."""
    _python()
    return _VENV / "share"


def rclpy(request: dict) -> dict:
    """One request to ``ros2_oracle.py`` (its docstring says what it answers)."""
    proc = subprocess.run([str(_python()), str(_ROOT / "tests" / "ros2_oracle.py")],
                          input=json.dumps(request), capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


def plain(msg):
    """A message of rosbags' type store as the oracle's nested JSON values (field names are
    the message definition's in both)."""
    import dataclasses

    import numpy as np

    if dataclasses.is_dataclass(msg):
        return {f.name: plain(getattr(msg, f.name)) for f in dataclasses.fields(msg)
                if f.name[0].islower()}  # (ROS's fields; not rosbags' __msgtype__, constants)
    if isinstance(msg, (list, tuple, np.ndarray)):
        return [plain(v) for v in msg]
    if isinstance(msg, np.generic):
        return msg.item()
    return msg
