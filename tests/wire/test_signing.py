"""Tamper evidence (``tubempc.wire.signing``): a signed recording verifies with its key; a
copy rewritten by someone without the key — one payload changed, a record removed or added,
the signatures cut out, the opening record's key id removed — is reported tampered, naming
the first record that differs; a truncated file verifies as far as it goes; without the key
(or with another) nothing is vouched for. The copies are made with ``mcap``'s own writer,
record for record, as a tamperer would."""

from __future__ import annotations

import base64
import hmac

import pytest
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from tubempc.errors import RecordingError
from tubempc.wire import messages as m
from tubempc.wire import recording as rec
from tubempc.wire import signing

KEY = bytes(range(32))


def _state(k: int) -> bytes:
    return m.encode(m.State(robot="r0", seq=k, stamp_ns=10 + k, k=k, t=0.1 * k,
                            pose=[float(k), 0.0, 0.0], slip_measured=[0.0, 0.0],
                            V_applied=[0.0, 0.0], status="ok"))  # fmt: skip


def _signed(path, n=12, key=KEY, **kw):
    with rec.RecordingWriter(path, signing_key=key, flush_every_messages=4, **kw) as w:
        for k in range(n):
            w.write("tubempc/r0/state", _state(k), 1000 + k)
            if k == 5:
                w.add_metadata("tubempc.note", {"what": "halfway"})
    return path


def _copy(src, dst, change=None, drop=None, add_after=None, skip_signatures=False,
          header=None):  # fmt: skip
    """Rewrite ``src`` record for record with mcap's writer: ``change(i, data)`` for the i-th
    message's payload, ``drop`` / ``add_after`` a message index, the signature records left
    out, the opening metadata replaced by ``header(entries)``."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        w = Writer(out)
        w.start()
        schemas, channels, i = {}, {}, -1
        first_meta = True
        for record in StreamReader(f).records:
            if isinstance(record, Schema):
                schemas[record.id] = w.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                channels[record.id] = w.register_channel(
                    record.topic, record.message_encoding, schemas.get(record.schema_id, 0),
                    dict(record.metadata))  # fmt: skip
            elif isinstance(record, Metadata):
                if skip_signatures and record.name == signing.SIGNATURE:
                    continue
                entries = dict(record.metadata)
                if first_meta and header is not None:
                    entries = header(entries)
                first_meta = False
                w.flush()  # (mcap puts metadata before an open chunk: keep the order)
                w.add_metadata(record.name, entries)
            elif isinstance(record, Message):
                i += 1
                if i == drop:
                    continue
                data = change(i, record.data) if change else record.data
                w.add_message(channels[record.channel_id], record.log_time, data,
                              record.publish_time, record.sequence)  # fmt: skip
                if i == add_after:
                    w.add_message(channels[record.channel_id], record.log_time, data,
                                  record.publish_time, record.sequence + 1)  # fmt: skip
        w.finish()
    return dst


def test_a_signed_recording_verifies_with_its_key(tmp_path):
    path = _signed(tmp_path / "run.mcap")
    report = rec.scan(path, KEY)
    v = report.signature
    assert report.complete and v["status"] == "verified", v
    # 12 messages, the opening record and the note: every record signed
    assert v["records"] == 14 and v["uncovered"] == 0 and v["signatures"] >= 4
    assert v["text"] == "verified: 14 records signed"
    assert report.metadata[rec.RECORDING_METADATA][signing.KEY_ID_FIELD] == signing.key_id(KEY)
    # a copy record for record (what a tamperer's tool does when it changes nothing)
    assert rec.scan(_copy(path, tmp_path / "same.mcap"), KEY).signature["status"] == "verified"


def test_one_changed_payload_is_named(tmp_path):
    path = _signed(tmp_path / "run.mcap")
    bad = _copy(path, tmp_path / "bad.mcap", change=lambda i, d: _state(100) if i == 7 else d)
    v = rec.scan(bad, KEY).signature
    assert v["status"] == "tampered", v
    # the 9th record: the opening metadata, messages 0-5, the note, messages 6, 7
    assert v["at"].startswith("record 10 (tubempc/r0/state, log time 1007)"), v


@pytest.mark.parametrize("how, at", [
    # message 3 is record 5: the last one before it stands, then one is missing
    ({"drop": 3}, "record 4 (tubempc/r0/state, log time 1002): records were removed after it"),
    ({"add_after": 3}, "record 6 (tubempc/r0/state, log time 1003): records were added here"),
])  # fmt: skip
def test_a_removed_or_added_record_is_named(tmp_path, how, at):
    path = _signed(tmp_path / "run.mcap")
    v = rec.scan(_copy(path, tmp_path / "bad.mcap", **how), KEY).signature
    assert v["status"] == "tampered" and v["at"] == at, v


def test_cut_out_signatures_or_key_id_are_missed(tmp_path):
    path = _signed(tmp_path / "run.mcap")
    v = rec.scan(_copy(path, tmp_path / "a.mcap", skip_signatures=True), KEY).signature
    assert v["status"] == "tampered" and "no signature" in v["at"], v
    v = rec.scan(_copy(path, tmp_path / "a.mcap", skip_signatures=True)).signature
    assert v["status"] == "tampered", v  # no key needed to see that

    def unsigned_header(entries):
        return {k: x for k, x in entries.items() if k != signing.KEY_ID_FIELD}

    v = rec.scan(_copy(path, tmp_path / "b.mcap", header=unsigned_header), KEY).signature
    assert v["status"] == "tampered" and "opening record" in v["at"], v


def test_a_forged_signature_needs_the_key(tmp_path):
    """Changing a payload and recomputing the chain with another key: the key id gives it
    away; keeping the key id: the tags do not match."""
    path = _signed(tmp_path / "run.mcap")
    other = bytes(32)
    forged = _signed(tmp_path / "forged.mcap", key=other)
    v = rec.scan(forged, KEY).signature
    assert v["status"] == "unchecked" and "not the key given" in v["at"], v

    def claim(entries):
        return {**entries, signing.KEY_ID_FIELD: signing.key_id(KEY)}

    _copy(forged, tmp_path / "claimed.mcap", header=claim)
    v = rec.scan(tmp_path / "claimed.mcap", KEY).signature
    assert v["status"] in ("tampered", "unchecked") and v["status"] != "verified", v
    assert rec.scan(path, KEY).signature["status"] == "verified"


def test_a_truncated_file_verifies_as_far_as_it_goes(tmp_path):
    path = _signed(tmp_path / "run.mcap", n=40)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    report = rec.scan(cut, KEY)
    v = report.signature
    assert not report.complete and v["status"] == "verified", v
    assert 0 < v["records"] <= report.messages + 2 and v["uncovered"] <= 4


def test_without_the_key_nothing_is_vouched_for(tmp_path):
    path = _signed(tmp_path / "run.mcap")
    v = signing.Verification(**{k: x for k, x in rec.scan(path).signature.items()
                                if k != "text"})  # fmt: skip
    assert v.status == "unchecked" and not v.vouches
    with rec.RecordingWriter(tmp_path / "plain.mcap") as w:
        w.write("tubempc/r0/state", _state(0), 1)
    assert rec.scan(tmp_path / "plain.mcap", KEY).signature["status"] == "unsigned"


def test_each_part_of_a_rotating_recording_is_signed(tmp_path):
    with rec.RotatingRecorder(tmp_path / "run.mcap", rotate_bytes=600, signing_key=KEY,
                              flush_every_messages=2) as r:  # fmt: skip
        for k in range(30):
            r.write("tubempc/r0/state", _state(k), 1000 + k)
    assert len(r.paths) > 2
    for p in r.paths:
        assert rec.scan(p, KEY).signature["status"] == "verified", p


def test_the_chain_is_hmac_sha256_of_the_documented_bytes():
    """A second formulation of the first step from the module's documented layout."""
    s = signing.Signer(KEY)
    s.metadata("n", {"b": "2", "a": "1"})
    sig = s.signature()
    h0 = hmac.digest(KEY, b"tubempc-recording-v1", "sha256")
    h1 = hmac.digest(KEY, h0 + b"dn\0a\x001\0b\x002\0", "sha256")
    assert sig["chain"] == h1.hex() and base64.b64decode(sig["tags"]) == h1[:4]


def test_a_bad_key_file_is_refused_by_name(tmp_path):
    (tmp_path / "k").write_text("not hex")
    with pytest.raises(RecordingError, match="not a signing key"):
        signing.read_key(tmp_path / "k")
    with pytest.raises(RecordingError, match="cannot read"):
        signing.read_key(tmp_path / "missing")
    (tmp_path / "short").write_text("00" * 4)
    with pytest.raises(RecordingError, match="at least 16 bytes"):
        signing.read_key(tmp_path / "short")


@pytest.mark.network
def test_a_demo_recording_rewritten_is_reported_tampered(tmp_path, capsys):
    """The demo signs its recording with a key of the run (``secrets/recording.key``);
    ``analyze`` finds the key beside the file and says verified. The same recording with the
    robot's states moved by 1 m, every other record as it was (what the second round of the
    trust review did, reporting 1.03 m of error and 277 violations without a warning):
    ``analyze`` says tampered, naming the first state, and the report warns."""
    import json
    import subprocess

    import msgpack

    from services.cli import main
    from services.launcher import service_argv

    out = tmp_path / "demo"
    done = subprocess.run(service_argv("demo", "--scenario", "smoke", "--out", str(out),
                                       "--no-report", "--json"),
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)
    assert result["ok"] and result["signature"]["status"] == "verified", result["signature"]

    def analyze(*extra):  # as a user runs it (in this process: the CLI's own main)
        capsys.readouterr()
        assert main(["analyze", str(out / "run.mcap"), "--json", *extra]) == 0
        got = capsys.readouterr()
        return json.loads(got.out), got.err

    summary, _ = analyze()
    assert summary["recording"]["signature"]["status"] == "verified"
    assert summary["integrity"]["agreement"]["agrees"] is True
    original = out / "original.mcap"
    (out / "run.mcap").rename(original)

    def shifted(i, data):
        msg = msgpack.unpackb(data)
        if isinstance(msg, dict) and msg.get("_t") == "tubempc.State":
            msg["pose"][0] += 1.0
            return msgpack.packb(msg)
        return data

    _copy(original, out / "run.mcap", change=shifted)
    summary, err = analyze()
    sig = summary["recording"]["signature"]
    assert sig["status"] == "tampered" and "tubempc/r0/state" in sig["at"], sig
    assert "tampered" in err  # the warning on stderr
    page = tmp_path / "report.html"
    assert main(["report", str(out / "run.mcap"), "-o", str(page)]) == 0
    assert "The recording was changed after it was written" in page.read_text()
    # without the key nothing says verified either, and the record contradicts itself: the
    # controller's own errors (in its commands) are not the plant's states' any more
    (out / "secrets" / "recording.key").rename(tmp_path / "elsewhere.key")
    summary, _ = analyze()
    assert summary["recording"]["signature"]["status"] == "unchecked"
    agreement = summary["integrity"]["agreement"]
    assert agreement["agrees"] is False and agreement["disagree"] == agreement["checked"] > 0
    assert abs(agreement["max_diff"] - 1.0) < 0.05, agreement  # the 1 m moved
    assert "disagree" in page.read_text()
    summary, _ = analyze("--key", str(tmp_path / "elsewhere.key"))
    assert summary["recording"]["signature"]["status"] == "tampered"
