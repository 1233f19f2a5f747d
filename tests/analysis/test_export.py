"""Exports: the Foxglove MCAP (JSON channels, the 3-D scene in well-known schemas, read by the
TypeScript reader too) and CSV per channel, round trips."""

import csv
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from _require import unavailable
from foxglove_proto import decode
from mcap.reader import make_reader

from tubempc.analysis.export import csv_name, export_csv, export_foxglove
from tubempc.scenario import load_scenario
from tubempc.wire import messages as m
from tubempc.wire.recording import INVALID_TOPIC, RecordingWriter, encode_invalid, read_decoded


@pytest.fixture
def recording(tmp_path, rng):
    path = tmp_path / "run.mcap"
    scenario = load_scenario("smoke")
    t0 = 1_700_000_000_000_000_000
    with RecordingWriter(path) as w:
        info = m.RunInfo(seq=0, stamp_ns=t0, scenario=scenario.to_dict(), robots=("r0",),
                         clock="lockstep")  # fmt: skip
        w.write("tubempc/run/info", m.encode(info), t0)
        ev = m.Event(seq=0, stamp_ns=t0, service="plant", kind="started", text="1 robot")
        w.write("tubempc/events/plant", m.encode(ev), t0 + 1)
        for k in range(12):
            st = m.State(robot="r0", seq=k, stamp_ns=t0 + k * 10**6, k=k, t=0.35 * k,
                         pose=rng.normal(size=3), slip_measured=rng.uniform(0, 0.3, 2),
                         V_applied=rng.uniform(-2, 2, 2), status="ok")  # fmt: skip
            w.write("tubempc/r0/state", m.encode(st), st.stamp_ns + 500, sequence=k)
            d = m.Diagnostics(robot="r0", seq=k, stamp_ns=st.stamp_ns, k=k, qp_status="solved",
                              qp_iterations=6, qp_time_ms=0.1, tube_time_ms=0.05,
                              fallback="none", tube_support=rng.uniform(size=6 if k else 4),
                              tightened_x_b=rng.uniform(size=6), tightened_u_b=rng.uniform(size=4),
                              nominal_state=rng.normal(size=3),
                              nominal_plan=0.1 * rng.normal(size=12 if k else 0))  # fmt: skip
            w.write("tubempc/r0/diag", m.encode(d), st.stamp_ns + 900, sequence=k)
        w.write(INVALID_TOPIC, encode_invalid("tubempc/r0/cmd", "not msgpack", b"\x00\x01"),
                t0 + 10**9)  # fmt: skip
    return path


def _originals(path):
    return [(x.topic, x.log_time_ns, x.publish_time_ns, x.message) for x in read_decoded(path)]


WELL_KNOWN = {"foxglove.FrameTransforms", "foxglove.SceneUpdate", "foxglove.PosesInFrame",
              "foxglove.Log"}  # fmt: skip
RECORDED = {"tubempc/run/info", "tubempc/events/plant", "tubempc/r0/state", "tubempc/r0/diag",
            INVALID_TOPIC}  # fmt: skip


def _read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        got = [(ch.topic, msg.log_time, msg.publish_time, msg.data, sc)
               for sc, ch, msg in reader.iter_messages()]  # fmt: skip
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
    return summary, got, meta


def test_foxglove_export_round_trips(recording, tmp_path):
    out = tmp_path / "fox.mcap"
    result = export_foxglove(recording, out)
    assert result.skipped == 0
    summary, got, meta = _read(out)
    encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
    assert {t for t, e in encodings.items() if e == "json"} == RECORDED | {"/foxglove/r0/bounds"}
    assert {s.name for s in summary.schemas.values() if s.encoding == "protobuf"} == WELL_KNOWN
    assert meta["tubempc.export"]["source_complete"] == "true"
    assert meta["tubempc.export"]["scene"] == "true"
    assert "tubempc.recording" in meta
    originals = _originals(recording)
    decoded = [(t, lt, json.loads(d), sc.name) for t, lt, _p, d, sc in got
               if t in RECORDED and t != INVALID_TOPIC]  # fmt: skip
    assert len(decoded) == len(originals)
    assert sum(result.channels[t] for t in RECORDED) == len(originals) + 1
    for (topic, log, obj, schema), (t2, l2, _p2, msg) in zip(decoded, originals):
        assert (topic, log, schema) == (t2, l2, msg.SCHEMA)
        back = type(msg)(**{k: v for k, v in obj.items() if k not in ("_t", "_v")})
        assert back == msg  # exact: JSON keeps float64 through repr (seq and stamp_ns too)
    invalid = json.loads([g for g in got if g[0] == INVALID_TOPIC][0][3])
    assert invalid["reason"] == "not msgpack" and invalid["payload_base64"] == "AAE="


def _decode_protobuf(schema, data):
    """Decode a message with the FileDescriptorSet its schema carries (as Foxglove does)."""
    return decode(schema.name, schema.data, data)


def test_foxglove_export_draws_the_robot_its_path_and_its_tube(recording, tmp_path):
    from tubempc.robot.error import error_to_world
    from tubempc.scenario import build_reference

    out = tmp_path / "fox.mcap"
    export_foxglove(recording, out)
    _summary, got, _meta = _read(out)
    states = [x.message for x in read_decoded(recording) if x.topic == "tubempc/r0/state"]
    diags = [x.message for x in read_decoded(recording) if x.topic == "tubempc/r0/diag"]
    tfs = [_decode_protobuf(sc, d) for t, _l, _p, d, sc in got if t == "/tf"]
    assert len(tfs) == len(states)
    for tf, st in zip(tfs, states):
        robot = [x for x in tf.transforms if x.child_frame_id == "r0"][0]
        assert robot.parent_frame_id == "world"
        assert (robot.translation.x, robot.translation.y) == (st.pose[0], st.pose[1])
        assert np.isclose(2 * np.arctan2(robot.rotation.z, robot.rotation.w), st.pose[2])
        assert {x.child_frame_id for x in tf.transforms} == {"r0", "r0/reference"}
    ref = build_reference(load_scenario("smoke")).pose
    path = [_decode_protobuf(sc, d) for t, _l, _p, d, sc in got if t == "/foxglove/path"]
    line = path[0].entities[0].lines[0]
    assert path[0].entities[0].id == "reference_path"
    assert np.allclose([(p.x, p.y) for p in line.points], ref[:, :2])
    scenes = [_decode_protobuf(sc, d) for t, _l, _p, d, sc in got if t == "/foxglove/r0/scene"]
    ids = [e.id for s in scenes for e in s.entities]
    assert ids.count("body") == len(states) and ids.count("tube") == len(diags)
    tubes = [e for s in scenes for e in s.entities if e.id == "tube"]
    for tube, d in zip(tubes, diags):
        # the second loop is the tightened set E ⊖ R_N around the reference pose of step k
        st = states[d.k]
        b = d.tightened_x_b
        corners = np.array([[-b[3], -b[4]], [b[0], -b[4]], [b[0], b[1]], [-b[3], b[1]]])
        want = error_to_world(corners, ref[d.k], st.pose[2])
        assert np.allclose([(p.x, p.y) for p in tube.lines[1].points], want)
        # a robot whose error is a corner of the set stands at that corner
        c, s_ = np.cos(st.pose[2]), np.sin(st.pose[2])
        e = np.array([[c, s_], [-s_, c]]) @ (ref[d.k, :2] - want[2])
        assert np.allclose(e, [b[0], b[1]])
    # the QP's nominal prediction over the horizon (N = 3: 4 states), from step 1 on
    plans = [(e, s.entities[0].timestamp) for s in scenes for e in s.entities
             if e.id == "nominal_prediction"]  # fmt: skip
    assert len(plans) == len(diags) - 1
    for (plan, _ts), d in zip(plans, diags[1:]):
        z = d.nominal_plan.reshape(-1, 3)
        pts = np.array([(p.x, p.y) for p in plan.lines[0].points])
        assert pts.shape == (4, 2)
        for i, (e, q) in enumerate(zip(z, pts)):
            # a robot at that point, with the heading the prediction implies, has error e
            r = ref[min(d.k + i, len(ref) - 1)]
            th = r[2] - e[2]
            c, s_ = np.cos(th), np.sin(th)
            assert np.allclose(np.array([[c, s_], [-s_, c]]) @ (r[:2] - q), e[:2])
    logs = [_decode_protobuf(sc, d) for t, _l, _p, d, sc in got if t == "/foxglove/log"]
    assert [(x.name, x.message) for x in logs] == [("plant", "started: 1 robot")]


def test_foxglove_export_without_run_info_has_the_json_channels_only(recording, tmp_path):
    out = tmp_path / "fox.mcap"
    result = export_foxglove(recording, out, topics=["tubempc/r0/*"])
    assert set(result.channels) == {"tubempc/r0/state", "tubempc/r0/diag", "/foxglove/r0/bounds"}
    summary, got, meta = _read(out)
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    assert meta["tubempc.export"]["scene"] == "false"
    bounds = [json.loads(d) for t, _l, _p, d, _s in got if t == "/foxglove/r0/bounds"]
    assert "e_max" not in bounds[0] and len(bounds[1]["tightened_max"]) == 3


def test_foxglove_messages_validate_against_their_schemas(recording, tmp_path):
    import jsonschema

    out = tmp_path / "fox.mcap"
    export_foxglove(recording, out)
    seen = set()
    with open(out, "rb") as f:
        for schema, _channel, msg in make_reader(f).iter_messages():
            if schema.encoding != "jsonschema":
                continue
            jsonschema.validate(json.loads(msg.data), json.loads(schema.data))
            seen.add(schema.name)
    assert {"tubempc.State", "tubempc.Diagnostics", "tubempc.RunInfo", "tubempc.Event",
            "tubempc.foxglove.Bounds"} <= seen  # fmt: skip
    with pytest.raises(jsonschema.ValidationError):
        bad = m.State(robot="r0", seq=0, stamp_ns=0, k=0, t=0.0, pose=[0, 0, 0],
                      slip_measured=[0, 0], V_applied=[0, 0], status="ok").to_dict()  # fmt: skip
        bad["pose"] = [0.0, 0.0]
        jsonschema.validate(bad, m.schema_json(m.State))


def test_foxglove_export_selects_topics_and_reads_truncated_sources(recording, tmp_path):
    result = export_foxglove(recording, tmp_path / "s.mcap", topics=["tubempc/*/state"])
    assert result.channels == {"tubempc/r0/state": 12}  # no run info: no scene
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = export_foxglove(cut, tmp_path / "c.mcap")
    assert not result.source.complete
    with open(tmp_path / "c.mcap", "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == result.messages


JS = Path(__file__).resolve().parents[1] / "js"


def test_the_typescript_reader_sees_the_scene(recording, tmp_path):
    """@mcap/core (the reader Foxglove itself uses) reads the export: the well-known schemas,
    and, decoded with the descriptors in the file, the path, the robot and the tube."""
    node = shutil.which("node")
    if node is None:
        unavailable("node is not installed (Debian: nodejs, npm; then scripts/setup)")
    assert (JS / "node_modules" / "@mcap" / "core").is_dir(), "run scripts/setup (npm ci)"
    out = tmp_path / "fox.mcap"
    export_foxglove(recording, out)
    proc = subprocess.run([node, str(JS / "read_export.mjs"), str(out)], capture_output=True,
                          text=True, timeout=120, check=True)  # fmt: skip
    got = json.loads(proc.stdout)
    assert WELL_KNOWN <= {s["name"] for s in got["schemas"] if s["encoding"] == "protobuf"}
    ch = got["channels"]
    assert ch["/tf"] == {"schema": "foxglove.FrameTransforms", "messageEncoding": "protobuf",
                         "count": 12}  # fmt: skip
    assert ch["tubempc/r0/state"]["messageEncoding"] == "json"
    assert got["decoded"] == {t: c["count"] for t, c in ch.items()}
    ent = got["entities"]
    assert ent["/foxglove/path"]["reference_path"]["line_points"] == [20]
    body = ent["/foxglove/r0/scene"]["body"]
    assert body["frame_id"] == "r0" and body["cubes"] == 3 and body["updates"] == 12
    tube = ent["/foxglove/r0/scene"]["tube"]
    assert tube["frame_id"] == "world" and tube["line_points"] == [4, 4, 4]
    assert tube["updates"] == 12
    plan = ent["/foxglove/r0/scene"]["nominal_prediction"]
    assert plan["frame_id"] == "world" and plan["line_points"] == [4] and plan["updates"] == 11
    first, last, n = got["transforms"]["world->r0"]
    assert n == 12 and first != last
    assert got["logs"] == [{"name": "plant", "level": "INFO", "message": "started: 1 robot"}]


def test_csv_export_round_trips(recording, tmp_path):
    result = export_csv(recording, tmp_path / "csv")
    names = {p.name for p in result.paths}
    assert names == {
        csv_name(t)
        for t in (
            "tubempc/run/info",
            "tubempc/events/plant",
            "tubempc/r0/state",
            "tubempc/r0/diag",
            INVALID_TOPIC,
        )
    }
    states = [x.message for x in read_decoded(recording) if x.topic == "tubempc/r0/state"]
    with open(tmp_path / "csv" / csv_name("tubempc/r0/state"), newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(states)
    assert list(rows[0])[:5] == ["log_time_ns", "publish_time_ns", "robot", "seq", "stamp_ns"]
    for row, st in zip(rows, states):
        assert np.array_equal([float(row[f"pose_{i}"]) for i in range(3)], st.pose)
        assert [float(row[f"V_applied_{i}"]) for i in range(2)] == list(st.V_applied)
        assert int(row["k"]) == st.k and row["status"] == st.status
    with open(tmp_path / "csv" / csv_name("tubempc/r0/diag"), newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["tube_support_5"] == "" and rows[1]["tube_support_5"] != ""  # padded
    with open(tmp_path / "csv" / csv_name("tubempc/run/info"), newline="") as f:
        info = list(csv.DictReader(f))[0]
    assert json.loads(info["scenario"])["scenario"]["name"] == "smoke"
    assert json.loads(info["robots"]) == ["r0"]


def test_export_cli(recording, tmp_path):
    from services.cli import main

    assert main(["export", str(recording), "--format", "csv", "--out", str(tmp_path / "c")]) == 0
    assert main(["export", str(recording), "--format", "foxglove", "--out",
                 str(tmp_path / "f.mcap")]) == 0  # fmt: skip
    assert main(["export", str(tmp_path / "nope.mcap"), "--format", "csv", "--out",
                 str(tmp_path / "x")]) == 1  # fmt: skip
    assert main(["export", str(recording), "--format", "foxglove", "--out",
                 str(recording)]) == 1  # never over the source  # fmt: skip


def test_an_announcement_of_a_reference_beyond_its_bound_draws_nothing_and_stops_nothing():
    """A run's announcement whose reference would exceed the bound (here ~4 million samples)
    is refused by the converter as by every reader: the JSON channels only, no exception;
    the run's real announcement after it is taken."""
    from tubempc.analysis.scene import SceneConverter
    from tubempc.scenario import load_scenario

    scenario = load_scenario("smoke")
    huge = scenario.to_dict()
    huge["trajectory"]["distance_m"] = 1e6
    conv = SceneConverter()
    for n, desc in enumerate((huge, scenario.to_dict())):
        info = m.RunInfo(seq=n, stamp_ns=1, scenario=desc, robots=("r0",), clock="lockstep")
        outs = conv.convert("tubempc/run/info", m.encode(info), 10 + n)
        if n == 0:
            assert [o.topic for o in outs] == ["tubempc/run/info"] and conv.plots is None
    assert conv.has_scene and any(o.topic == "/foxglove/path" for o in outs)


def test_a_converter_still_takes_a_scenario_by_its_old_name():
    from tubempc.analysis.scene import SceneConverter
    from tubempc.scenario import load_scenario

    with pytest.warns(DeprecationWarning, match="SceneConverter\\(run=...\\)"):
        conv = SceneConverter(scenario=load_scenario("smoke"))
    assert conv.has_scene and conv.spec.kind == "robot"
