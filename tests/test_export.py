"""Exports: a JSON MCAP for Foxglove (jsonschema schemas) and CSV per channel, round trips."""

import csv
import json

import numpy as np
import pytest
from mcap.reader import make_reader

from tubempc import messages as m
from tubempc.analysis.export import csv_name, export_csv, export_foxglove
from tubempc.recording import INVALID_TOPIC, RecordingWriter, encode_invalid, read_decoded
from tubempc.scenario import load_scenario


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
                              nominal_state=rng.normal(size=3))  # fmt: skip
            w.write("tubempc/r0/diag", m.encode(d), st.stamp_ns + 900, sequence=k)
        w.write(INVALID_TOPIC, encode_invalid("tubempc/r0/cmd", "not msgpack", b"\x00\x01"),
                t0 + 10**9)  # fmt: skip
    return path


def _originals(path):
    return [(x.topic, x.log_time_ns, x.publish_time_ns, x.message) for x in read_decoded(path)]


def test_foxglove_export_round_trips(recording, tmp_path):
    out = tmp_path / "fox.mcap"
    result = export_foxglove(recording, out)
    assert result.messages == 2 + 24 + 1 and result.skipped == 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        got = [(ch.topic, msg.log_time, msg.publish_time, json.loads(msg.data), sc.name)
               for sc, ch, msg in reader.iter_messages()]  # fmt: skip
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
    assert meta["tubempc.export"]["source_complete"] == "true"
    assert "tubempc.recording" in meta
    originals = _originals(recording)
    decoded = [g for g in got if g[0] != INVALID_TOPIC]
    assert len(decoded) == len(originals)
    for (topic, log, pub, obj, schema), (t2, l2, p2, msg) in zip(decoded, originals):
        assert (topic, log, pub, schema) == (t2, l2, p2, msg.SCHEMA)
        back = type(msg)(**{k: v for k, v in obj.items() if k not in ("_t", "_v")})
        assert back == msg  # exact: JSON keeps float64 through repr
    invalid = [g for g in got if g[0] == INVALID_TOPIC][0]
    assert invalid[3]["reason"] == "not msgpack" and invalid[3]["payload_base64"] == "AAE="


def test_foxglove_messages_validate_against_their_schemas(recording, tmp_path):
    import jsonschema

    out = tmp_path / "fox.mcap"
    export_foxglove(recording, out)
    seen = set()
    with open(out, "rb") as f:
        for schema, _channel, msg in make_reader(f).iter_messages():
            jsonschema.validate(json.loads(msg.data), json.loads(schema.data))
            seen.add(schema.name)
    assert {"tubempc.State", "tubempc.Diagnostics", "tubempc.RunInfo", "tubempc.Event"} <= seen
    with pytest.raises(jsonschema.ValidationError):
        bad = m.State(robot="r0", seq=0, stamp_ns=0, k=0, t=0.0, pose=[0, 0, 0],
                      slip_measured=[0, 0], V_applied=[0, 0], status="ok").to_dict()  # fmt: skip
        bad["pose"] = [0.0, 0.0]
        jsonschema.validate(bad, m.schema_json(m.State))


def test_foxglove_export_selects_topics_and_reads_truncated_sources(recording, tmp_path):
    result = export_foxglove(recording, tmp_path / "s.mcap", topics=["tubempc/*/state"])
    assert result.channels == {"tubempc/r0/state": 12}
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = export_foxglove(cut, tmp_path / "c.mcap")
    assert not result.source.complete
    with open(tmp_path / "c.mcap", "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == result.messages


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
