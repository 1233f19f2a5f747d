"""The shipped Foxglove layout: it is what the code builds, and it references only channels,
frames and message paths that an export of a run actually has."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
from foxglove_proto import decode
from mcap.reader import make_reader

from tubempc.analysis.export import export_foxglove
from tubempc.analysis.layout import placed_panels, plot_paths
from tubempc.kinds.robot.foxglove import SHIPPED, foxglove_layout
from tubempc.scenario import load_scenario
from tubempc.wire import messages as m
from tubempc.wire.recording import RecordingWriter

ROOT = Path(__file__).resolve().parents[2]
PATH = re.compile(r"^(?P<topic>[A-Za-z0-9_/-]+)\.(?P<field>[A-Za-z_][A-Za-z0-9_]*)"
                  r"(?:\[(?P<index>\d+)\])?$")  # fmt: skip


@pytest.fixture
def export(tmp_path, rng):
    """An export of a recording with every kind of message of a robot run."""
    path = tmp_path / "run.mcap"
    scenario = load_scenario("smoke")
    t0 = 1_700_000_000_000_000_000
    with RecordingWriter(path) as w:
        info = m.RunInfo(seq=0, stamp_ns=t0, scenario=scenario.to_dict(), robots=("r0",),
                         clock="lockstep")  # fmt: skip
        w.write("tubempc/run/info", m.encode(info), t0)
        ev = m.Event(seq=0, stamp_ns=t0, service="plant", kind="started", text="1 robot")
        w.write("tubempc/events/plant", m.encode(ev), t0 + 1)
        for k in range(5):
            ts = t0 + (k + 1) * 10**6
            st = m.State(robot="r0", seq=k, stamp_ns=ts, k=k, t=0.35 * k, pose=rng.normal(size=3),
                         slip_measured=[0.1, 0.1], V_applied=[0.5, 0.6], status="ok")  # fmt: skip
            w.write("tubempc/r0/state", m.encode(st), ts + 100)
            c = m.Command(robot="r0", seq=k, stamp_ns=ts + 200, k=k, V=[0.7, 0.8], u=[0, 0],
                          e=rng.normal(size=3) * 0.01, status="ok", step_time_ms=0.4,
                          design_hash="abc")  # fmt: skip
            w.write("tubempc/r0/cmd", m.encode(c), ts + 300)
            d = m.Diagnostics(robot="r0", seq=k, stamp_ns=ts + 200, k=k, qp_status="solved",
                              qp_iterations=6, qp_time_ms=0.1, tube_time_ms=0.05,
                              fallback="none", tube_support=np.full(6, 0.01),
                              tightened_x_b=np.array([0.49, 0.49, 0.33, 0.49, 0.49, 0.33]),
                              tightened_u_b=np.ones(4), nominal_state=np.zeros(3))  # fmt: skip
            w.write("tubempc/r0/diag", m.encode(d), ts + 400)
    out = tmp_path / "fox.mcap"
    export_foxglove(path, out)
    messages: dict[str, list] = {}
    frames: set[str] = set()
    with open(out, "rb") as f:
        reader = make_reader(f)
        channels = {c.topic: reader.get_summary().schemas[c.schema_id].name
                    for c in reader.get_summary().channels.values()}  # fmt: skip
        for sc, ch, msg in reader.iter_messages():
            if ch.message_encoding == "json":
                messages.setdefault(ch.topic, []).append(json.loads(msg.data))
            elif ch.topic == "/tf":
                tf = decode(sc.name, sc.data, msg.data)
                frames |= {t.child_frame_id for t in tf.transforms}
    return channels, messages, frames


def test_the_shipped_layout_is_the_one_the_code_builds():
    shipped = json.loads((ROOT / SHIPPED).read_text())
    assert shipped == foxglove_layout("r0")


def test_the_layout_references_only_what_the_export_writes(export):
    channels, messages, frames = export
    layout = json.loads((ROOT / SHIPPED).read_text())
    paths = plot_paths(layout)
    assert len(paths) >= 15
    for value in paths:
        mt = PATH.match(value)
        assert mt, f"not a plain message path: {value}"
        topic, name, index = mt["topic"], mt["field"], mt["index"]
        assert topic in channels, f"{value}: no channel {topic}"
        for obj in messages[topic]:
            assert name in obj, f"{value}: no field {name} in {topic}"
            v = obj[name] if index is None else obj[name][int(index)]
            assert isinstance(v, (int, float)) and not isinstance(v, bool), value
    panels = layout["configById"]
    three_d = [c for k, c in panels.items() if k.startswith("3D!")]
    assert len(three_d) == 1
    assert set(three_d[0]["topics"]) <= set(channels)
    assert {channels[t] for t in three_d[0]["topics"]} == {
        "foxglove.FrameTransforms", "foxglove.SceneUpdate", "foxglove.PosesInFrame"}
    assert three_d[0]["followTf"] in frames
    logs = [c for k, c in panels.items() if k.startswith("RosOut!")]
    assert [channels[c["topicToRender"]] for c in logs] == ["foxglove.Log"]
    # every panel of the mosaic is configured, every configured panel is placed
    assert placed_panels(layout) == set(panels)


def test_a_path_to_a_missing_field_would_be_caught(export):
    channels, messages, _frames = export
    assert "tube" in messages["/foxglove/r0/bounds"][0]
    assert "nope" not in messages["tubempc/r0/cmd"][0] and "/foxglove/r1/bounds" not in channels
