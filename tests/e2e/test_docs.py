"""docs/ runs as written: the worked example of docs/systems.md, and its field table covers the
file format the loader accepts."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from tubempc.systems import file as system_file
from tubempc.systems import load_system

DOCS = Path(__file__).resolve().parents[2] / "docs"
SYSTEMS_MD = (DOCS / "systems.md").read_text()


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", SYSTEMS_MD, flags=re.S)


def test_the_worked_example_runs(capsys):
    ns: dict = {}
    exec(compile(_blocks("python")[0], "docs/systems.md", "exec"), ns)
    assert ns["res"].status == "ok" and ns["res"].flags == ()
    assert ns["system"].U.contains(ns["res"].u, tol=1e-9)
    assert "{'state': 0, 'input': 0, 'any': 0}" in capsys.readouterr().out


def test_the_toml_of_the_example_is_the_shipped_system(tmp_path):
    path = tmp_path / "lpv2.toml"
    path.write_text(_blocks("toml")[0])
    doc, shipped = load_system(path), load_system("lpv2")
    assert doc.design_problem().problem_hash() == shipped.design_problem().problem_hash()
    assert (doc.x0 == shipped.x0).all() and doc.steps == shipped.steps


@pytest.mark.parametrize(
    "section, key", [(s, k) for s, keys in system_file._SECTIONS.items() for k in keys]
)
def test_every_field_of_the_loader_is_documented(section, key):
    assert f"`{section}.{key}`" in SYSTEMS_MD or re.search(
        rf"`{section}\.[a-zA-Z_]+`(, `[a-zA-Z_.]+`)*, `{key}`", SYSTEMS_MD
    ), f"{section}.{key} is not in docs/systems.md"


def test_the_example_toml_parses():
    assert tomllib.loads(_blocks("toml")[0])["system"]["name"] == "lpv2"


def test_the_ros2_mapping_example_is_a_valid_mapping(tmp_path):
    """docs/ros2.md's mapping file, read by the bridge's own reader, says what its comments
    say; every field the reader takes is in it."""
    from tubempc.ros2 import messages as rm
    from tubempc.ros2.plant import RobotTopics, SystemTopics, read_mapping

    text = (DOCS / "ros2.md").read_text()
    (block,) = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    path = tmp_path / "robot.toml"
    path.write_text(block)
    m = read_mapping(path)
    assert (m.domain, m.namespace, m.node) == (0, "/", "tubempc_bridge")
    assert m.topics("r0") == RobotTopics("/odom", "/cmd_vel", rm.TWIST_STAMPED, "/slip", (0, 0))
    assert m.system_topics("a0") == SystemTopics("/a0/state", "/a0/theta", "/a0/input")
    for name in (*RobotTopics.__dataclass_fields__, *SystemTopics.__dataclass_fields__):
        assert f"\n{name} = " in block, name
