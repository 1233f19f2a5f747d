"""tubempc.wire.messages: round trips, strict validation, and fuzzing of decode."""

from __future__ import annotations

import math
from typing import Annotated, ClassVar

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tubempc.errors import MessageError
from tubempc.wire import messages as m


def _state(**over):
    kw = dict(
        robot="r1",
        seq=3,
        stamp_ns=1_700_000_000_000_000_000,
        k=3,
        t=0.3,
        pose=[1.0, -2.0, 0.5],
        slip_measured=[0.1, 0.0],
        V_applied=[0.2, 0.25],
        status="ok",
    )
    kw.update(over)
    return m.State(**kw)


SAMPLES = {
    "State": _state(),
    "Command": m.Command(
        robot="robot_7",
        seq=0,
        stamp_ns=0,
        k=12,
        V=[0.3, -0.1],
        u=[0.01, 0.02],
        e=[0.0, 0.1, -0.05],
        status="shifted",
        step_time_ms=1.25,
        design_hash="sha256:0123abcd",
    ),
    "Diagnostics": m.Diagnostics(
        robot="r-2",
        seq=5,
        stamp_ns=10,
        k=5,
        qp_status="solved",
        qp_iterations=7,
        qp_time_ms=0.4,
        tube_time_ms=0.1,
        fallback="none",
        tube_support=np.linspace(0, 1, 17),
        tightened_x_b=[],
        tightened_u_b=[0.5, 0.5, 0.5, 0.5],
        nominal_state=[0.0, 0.0, 0.0],
    ),
    "DesignInfo": m.DesignInfo(
        seq=1,
        stamp_ns=2,
        design_hash="abc",
        problem_hash="def",
        schema_version=1,
        path="out/design.npz",
        n_facets=42,
    ),
    "Event": m.Event(seq=0, stamp_ns=1, service="plant", kind="started", text="hello ✓"),
    "Heartbeat": m.Heartbeat(seq=41, stamp_ns=7, service="controller0"),
    "RunInfo": m.RunInfo(
        seq=0,
        stamp_ns=1,
        scenario={"name": "s", "Ts": 0.1, "robots": 2, "slip": [0.1, None, True], "x": {}},
        robots=["r1", "r2"],
        clock="lockstep",
    ),
    "SystemState": m.SystemState(
        robot="a0",
        seq=2,
        stamp_ns=3,
        k=2,
        t=0.2,
        x=[1.0, -0.5, 0.25],
        theta=[0.3],
        theta_preview=[0.3, 0.31, 0.32],
        u_applied=[0.1],
        status="ok",
        run="abc123",
        applied="00ff00ff00ff00ff",
        ref_k=2,
    ),
    "SystemCommand": m.SystemCommand(
        robot="a0",
        seq=2,
        stamp_ns=4,
        k=2,
        u=[0.05],
        status="ok",
        step_time_ms=0.7,
        design_hash="sha256:99",
        run="abc123",
    ),
}


def test_registry_covers_every_type():
    ours = {name for name in m.MESSAGE_TYPES if name.startswith("tubempc.")}
    assert ours == {f"tubempc.{name}" for name in SAMPLES}  # (a kind may register its own)
    assert m.SCHEMA_VERSION == 2


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(name):
    msg = SAMPLES[name]
    data = m.encode(msg)
    assert isinstance(data, bytes)
    back = m.decode(data)
    assert type(back) is type(msg)
    assert back == msg
    assert m.decode(data, expected_type=type(msg)) == msg
    assert m.peek_type(data) is type(msg)
    # same bytes again: the codec is deterministic
    assert m.encode(back) == data
    # validated without the arrays (the recorder's): the same values, the arrays as lists
    lean = m.decode(data, arrays=False)
    assert type(lean) is type(msg) and m.encode(lean) == data
    for name in m._spec(type(msg)).arrays:
        assert type(getattr(lean, name)) is list
        assert getattr(lean, name) == getattr(back, name).tolist()


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_payload_layout(name):
    obj = msgpack.unpackb(m.encode(SAMPLES[name]))
    assert obj["_t"] == f"tubempc.{name}"
    assert obj["_v"] == 2
    assert isinstance(obj["seq"], int) and isinstance(obj["stamp_ns"], int)


def test_arrays_are_read_only_float64():
    s = _state(pose=np.array([1, 2, 3]))
    assert s.pose.dtype == np.float64 and s.pose.shape == (3,)
    with pytest.raises(ValueError):
        s.pose[0] = 5.0


def test_messages_are_frozen():
    s = _state()
    with pytest.raises(AttributeError):
        s.seq = 4  # type: ignore[misc]


def test_expected_type_mismatch():
    with pytest.raises(MessageError, match="expected tubempc.Command") as info:
        m.decode(m.encode(_state()), expected_type=m.Command)
    assert info.value.field == "_t"


def _payload(**over):
    obj = SAMPLES["State"].to_dict()
    for key, value in over.items():
        if value is _DELETE:
            del obj[key]
        else:
            obj[key] = value
    return msgpack.packb(obj, use_bin_type=True)


_DELETE = object()

BAD = [
    # (payload, field, match)
    ("not bytes", "payload", "must be bytes"),
    (b"\xc1", "payload", "not a msgpack"),
    (b"\x93\x01\x02\x03", "payload", "must be a msgpack map"),
    (msgpack.packb({"_t": "tubempc.Nope", "_v": 1}), "_t", "unknown message type"),
    (msgpack.packb({"_v": 1}), "_t", "unknown message type"),
    (_payload(_v=3), "_v", "unsupported schema version"),
    (_payload(_v=1), "_v", "unsupported schema version"),  # v1 has no run, no applied
    (_payload(_v=True), "_v", "unsupported schema version"),
    (_payload(pose=_DELETE), "pose", "missing"),
    (_payload(extra=1), "extra", "unexpected field"),
    (_payload(seq=True), "seq", "Expected `int`, got `bool`"),
    (_payload(seq=-1), "seq", "Expected `int` >= 0, got -1"),
    (_payload(seq=1.0), "seq", "Expected `int`, got `float`"),
    (_payload(stamp_ns=2**63), "stamp_ns", f"Expected `int` <= {2**63 - 1}"),
    (_payload(k="3"), "k", "Expected `int`, got `str`"),
    (_payload(t=float("nan")), "t", "must be finite"),
    (_payload(t=float("inf")), "t", "must be finite"),
    (_payload(t=False), "t", "Expected `float`, got `bool`"),
    (_payload(pose=[0.0, 0.0]), "pose", "Expected `array` of length >= 3"),
    (_payload(pose=[0.0, float("nan"), 0.0]), "pose", "finite"),
    (_payload(pose=[0.0, float("-inf"), 0.0]), "pose", "finite"),
    (_payload(pose=[0.0, True, 0.0]), "pose", r"`float`, got `bool` \(at \$\.pose\[1\]\)"),
    (_payload(pose=[[0.0], [0.0], [0.0]]), "pose", r"`float`, got `array` \(at \$\.pose\[0\]\)"),
    (_payload(pose="abc"), "pose", "Expected `array`, got `str`"),
    (_payload(slip_measured=[0.1, 1.0]), "slip_measured", r"< 1.0, got 1.0 \(at \$\.slip_m"),
    (_payload(slip_measured=[-0.1, 0.0]), "slip_measured", "`float` >= 0.0, got -0.1"),
    (_payload(V_applied=[0.0, 1e3]), "V_applied", "`float` <= 100.0, got 1000.0"),
    (_payload(status="flying"), "status", "Invalid enum value 'flying'"),
    (_payload(robot="bad id"), "robot", "must match"),
    (_payload(robot="x" * 65), "robot", "must match"),
    (_payload(robot="design"), "robot", "reserved"),
    (_payload(robot=7), "robot", "Expected `str`, got `int`"),
    (b"\x00" * (m.MAX_PAYLOAD_BYTES + 1), "payload", "larger than"),
    # found by a fuzzer: without `_v`, its default left room for a key given twice
    (_payload(_v=_DELETE), "_v", "missing"),
    (b"\x85\xa2_t\xb1tubempc.Heartbeat\xa3seq\x01\xa8stamp_ns\x07\xa7service\xa5plant"
     b"\xa3seq\x63", "_v", "missing"),
    # ... and a pattern's `$` took a final newline: "plant\n" passed as a name
    (_payload(robot="r0\n"), "robot", "must match"),
    (_payload(robot="x" * 64 + "\n"), "robot", "must match"),
    (_payload(run="ab\n"), "run", r"must match \[A-Za-z0-9:._-\]\{0,128\}, got"),
    (_payload(applied="\n"), "applied", "must match"),
    (b"\x81\xa1a" * 1000 + b"\xc0", "payload", "malformed|msgpack"),
]


@pytest.mark.parametrize("make", [
    lambda: m.Command(**{**_fields(SAMPLES["Command"]), "status": "ok\n"}),
    lambda: m.Command(**{**_fields(SAMPLES["Command"]), "design_hash": "h\n"}),
    lambda: m.Heartbeat(seq=1, stamp_ns=7, service="plant\n"),
])  # fmt: skip
def test_a_final_newline_is_no_part_of_a_name_token_or_hash(make):
    with pytest.raises(MessageError):
        make()


def test_peek_type_of_a_nesting_past_the_parser_is_a_refusal():
    with pytest.raises(MessageError) as info:
        m.peek_type(b"\x81\xa1a" * 1000 + b"\xc0")
    assert info.value.field == "payload"


def test_left_out_arrays_read_without_arrays_round_trip_and_compare():
    """Found by a fuzzer: a defaulted array left out of a payload read with ``arrays=False``
    was the tuple ``()`` where the same message read again had ``[]``; and a message read
    without arrays compared with one read with them raised (a list against an array)."""
    st = m.SystemState(robot="a0", seq=2, stamp_ns=3, k=2, t=0.2, x=[1.0], theta=[0.3])
    data = msgpack.packb({"_t": "tubempc.SystemState", "_v": 2, "robot": "a0", "seq": 2,
                          "stamp_ns": 3, "k": 2, "t": 0.2, "x": [1.0], "theta": [0.3]})  # fmt: skip
    a = m.decode(data, arrays=False)
    assert a.theta_preview == [] and a.u_applied == []
    assert m.decode(m.encode(a), arrays=False) == a
    assert a == m.decode(data) == st and m.decode(data) == a


@pytest.mark.parametrize("arrays", [True, False])
@pytest.mark.parametrize("data, field, match", BAD)
def test_decode_rejects(data, field, match, arrays):
    with pytest.raises(MessageError, match=match) as info:
        m.decode(data, arrays=arrays)  # (the recorder validates with arrays=False)
    assert info.value.field == field


def test_huge_variable_array_rejected_before_conversion():
    diag = SAMPLES["Diagnostics"].to_dict()
    diag["tube_support"] = [0.0] * (m.MAX_ARRAY_LEN + 1)
    with pytest.raises(MessageError) as info:
        m.decode(msgpack.packb(diag))
    # the decoder's length bound stops it while parsing
    assert info.value.field == "tube_support" and "length <= 4096" in str(info.value)
    with pytest.raises(MessageError, match="length <= 4096") as info:
        m.Diagnostics(**{**_fields(SAMPLES["Diagnostics"]), "tube_support": [0.0] * 5000})
    assert info.value.field == "tube_support"


def _fields(msg):
    return m.fields(msg)


CONSTRUCT_BAD = [
    ("Command", {"V": [101.0, 0.0]}, "V", r"`float` <= 100.0, got 101.0 \(at \$\.V\[0\]\)"),
    ("Command", {"step_time_ms": -1.0}, "step_time_ms", "`float` >= 0.0, got -1.0"),
    ("Command", {"status": "Not-A-Token"}, "status", r"must match \[a-z\]"),
    ("Command", {"design_hash": "a b"}, "design_hash", "must match"),
    ("Diagnostics", {"qp_iterations": np.int64(-1)}, "qp_iterations", "`int` >= 0, got -1"),
    ("Diagnostics", {"nominal_state": np.zeros((3, 1))}, "nominal_state",
     r"`float`, got `array` \(at \$\.nominal_state\[0\]"),
    ("Event", {"text": "x" * (m.MAX_TEXT_LEN + 1)}, "text", "`str` of length <= 4096"),
    ("Event", {"text": "\ud800"}, "text", "UTF-8"),
    ("Event", {"service": "a/b"}, "service", "must match"),
    ("RunInfo", {"robots": ["r1", "r1"]}, "robots", "unique"),
    ("RunInfo", {"robots": ["ok", "no/slash"]}, "robots", r"must match .*\(at \$\.robots\[1\]\)"),
    ("RunInfo", {"scenario": {"x": float("nan")}}, "scenario.x", "finite"),
    ("RunInfo", {"scenario": {"x": object()}}, "scenario.x", "JSON-able"),
    ("RunInfo", {"scenario": {"x": "y" * 70_000}}, "scenario", "larger than"),
    ("RunInfo", {"scenario": [1]}, "scenario", "must be a map"),
    ("DesignInfo", {"n_facets": 2**40}, "n_facets", f"`int` <= {2**31 - 1}, got {2**40}"),
]


@pytest.mark.parametrize("name, over, field, match", CONSTRUCT_BAD)
def test_construction_validates(name, over, field, match):
    msg = SAMPLES[name]
    with pytest.raises(MessageError, match=match) as info:
        type(msg)(**{**_fields(msg), **over})
    assert info.value.field == field


def test_bool_is_not_int_even_in_process():
    with pytest.raises(MessageError, match="Expected `int`, got `bool`"):
        _state(k=True)
    with pytest.raises(MessageError, match="Expected `float`, got `bool`"):
        _state(t=np.bool_(True))


def test_numpy_scalars_accepted_in_process():
    s = _state(k=np.int64(4), t=np.float32(0.5))
    assert s.k == 4 and type(s.k) is int and s.t == 0.5


def test_encode_refuses_non_messages():
    with pytest.raises(MessageError):
        m.encode({"_t": "tubempc.State"})  # type: ignore[arg-type]


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_schema_json(name):
    cls = type(SAMPLES[name])
    schema = m.schema_json(cls)
    obj = SAMPLES[name].to_dict()
    assert schema["title"] == cls.SCHEMA
    assert schema["additionalProperties"] is False
    assert set(schema["required"]) == set(obj) - m.OPTIONAL
    assert set(schema["properties"]) == set(obj) | (set(schema["properties"]) & m.OPTIONAL)
    # A minimal independent check of the schema against the sample's map.
    for key, value in obj.items():
        prop = schema["properties"][key]
        if "const" in prop:
            assert value == prop["const"]
        elif prop["type"] == "array":
            assert isinstance(value, list)
            assert len(value) <= prop["maxItems"]
            assert len(value) >= prop.get("minItems", 0)
        elif prop["type"] == "integer":
            assert isinstance(value, int) and prop["minimum"] <= value <= prop["maximum"]
        elif prop["type"] == "number":
            assert math.isfinite(value)
        elif prop["type"] == "string":
            assert isinstance(value, str)
        elif prop["type"] == "object":
            assert isinstance(value, dict)


# ----- wire format and the checks' fast paths -----------------------------------------------

# Bytes of the implementation before the codec got its fast paths (schema version 1): the wire
# format must not drift. Version 2 is derived from them below, by its documented change only.
GOLDEN_V1 = {
    "State": (
        dict(robot="r1", seq=3, stamp_ns=1_700_000_000_000_000_000, k=3, t=0.3,
             pose=[1.0, -2.0, 0.5], slip_measured=[0.1, 0.0], V_applied=[0.2, -0.25],
             status="ok"),
        "8ba25f74ad747562656d70632e5374617465a25f7601a5726f626f74a27231a373657103a87374616d705f6e"
        "73cf17979cfe362a0000a16b03a174cb3fd3333333333333a4706f736593cb3ff0000000000000cbc0000000"
        "00000000cb3fe0000000000000ad736c69705f6d6561737572656492cb3fb999999999999acb000000000000"
        "0000a9565f6170706c69656492cb3fc999999999999acbbfd0000000000000a6737461747573a26f6b"
    ),
    "Command": (
        dict(robot="robot_7", seq=9, stamp_ns=1_700_000_000_350_000_000, k=12, V=[0.3, -0.1],
             u=[0.01, 0.02], e=[0.0, 0.1, -0.05], status="shifted", step_time_ms=1.25,
             design_hash="sha256:0123abcd"),
        "8ca25f74af747562656d70632e436f6d6d616e64a25f7601a5726f626f74a7726f626f745f37a373657109a8"
        "7374616d705f6e73cf17979cfe4b069380a16b0ca15692cb3fd3333333333333cbbfb999999999999aa17592"
        "cb3f847ae147ae147bcb3f947ae147ae147ba16593cb0000000000000000cb3fb999999999999acbbfa99999"
        "9999999aa6737461747573a773686966746564ac737465705f74696d655f6d73cb3ff4000000000000ab6465"
        "7369676e5f68617368af7368613235363a3031323361626364"
    ),
    "Diagnostics": (
        dict(robot="r-2", seq=5, stamp_ns=10, k=5, qp_status="solved", qp_iterations=7,
             qp_time_ms=0.4, tube_time_ms=0.1, fallback="none", tube_support=[0.0, 0.25, 1.5],
             tightened_x_b=[], tightened_u_b=[0.5, 0.5], nominal_state=[0.0, -0.0, 1e-3]),
        "8fa25f74b3747562656d70632e446961676e6f7374696373a25f7601a5726f626f74a3722d32a373657105a8"
        "7374616d705f6e730aa16b05a971705f737461747573a6736f6c766564ad71705f697465726174696f6e7307"
        "aa71705f74696d655f6d73cb3fd999999999999aac747562655f74696d655f6d73cb3fb999999999999aa866"
        "616c6c6261636ba46e6f6e65ac747562655f737570706f727493cb0000000000000000cb3fd0000000000000"
        "cb3ff8000000000000ad7469676874656e65645f785f6290ad7469676874656e65645f755f6292cb3fe00000"
        "00000000cb3fe0000000000000ad6e6f6d696e616c5f737461746593cb0000000000000000cb800000000000"
        "0000cb3f50624dd2f1a9fc"
    ),
}  # fmt: skip

# Version 2 (docs/wire.md): the same map with _v = 2 and the new fields appended, in this order.
ADDED_V2 = {
    "State": [("run", ""), ("applied", ""), ("ref_k", -1)],
    "Command": [("run", "")],
    "Diagnostics": [("nominal_plan", [])],
}


def _to_v2(name: str, hex_v1: str) -> str:
    data = bytearray.fromhex(hex_v1)
    added = ADDED_V2.get(name, [])
    assert 0x80 <= data[0] <= 0x8F  # a fixmap: its count is in the first byte
    count = (data[0] & 0x0F) + len(added)
    # the map header: a fixmap up to 15 entries, a map 16 beyond
    header = bytes([0x80 | count]) if count <= 15 else b"\xde" + count.to_bytes(2, "big")
    data[0:1] = header
    version_at = data.index(bytes.fromhex("a25f7601"))  # "_v": 1
    data[version_at + 3] = 2
    for key, value in added:
        data += msgpack.packb(key) + msgpack.packb(value)
    return data.hex()


GOLDEN = {name: (kw, _to_v2(name, hx)) for name, (kw, hx) in GOLDEN_V1.items()}


@pytest.mark.parametrize("name", sorted(GOLDEN_V1))
def test_version_1_payloads_still_decode(name):
    """Recordings made before version 2 stay readable: the new fields take their defaults."""
    kw, hex_bytes = GOLDEN_V1[name]
    msg = m.decode(bytes.fromhex(hex_bytes), getattr(m, name))
    assert msg == getattr(m, name)(**kw)
    assert all(np.array_equal(getattr(msg, field), v) if isinstance(v, list)
               else getattr(msg, field) == v for field, v in ADDED_V2.get(name, []))


def test_run_nonce_and_applied_digest_travel():
    st = _state(run="a1b2c3", applied="00ff")
    assert m.decode(m.encode(st)) == st and st.run == "a1b2c3" and st.applied == "00ff"
    cmd = SAMPLES["Command"]
    digest = m.command_digest(cmd)
    assert len(digest) == 16 and digest == m.command_digest(m.decode(m.encode(cmd)))
    other = m.Command(**{**_fields(cmd), "V": np.array([0.3, -0.2])})
    assert m.command_digest(other) != digest


@pytest.mark.parametrize("name", sorted(GOLDEN))
@pytest.mark.parametrize("as_arrays", [False, True])
def test_golden_bytes(name, as_arrays):
    kw, hex_bytes = GOLDEN[name]
    if as_arrays:  # ndarray fields in process take a different fast path than lists
        kw = {k: np.array(v) if isinstance(v, list) else v for k, v in kw.items()}
    msg = getattr(m, name)(**kw)
    data = m.encode(msg)
    assert data == bytes.fromhex(hex_bytes)
    assert msgpack.packb(msg.to_dict(), use_bin_type=True) == data
    assert m.decode(data, getattr(m, name)) == msg


# Values the array fast path declines or that sit on its edges; the full check decides them.
ARRAY_EDGES = [
    # (field of a State, value, accepted)
    # the sum overflows, every element is finite: the full check decides (out of bounds)
    ("pose", [1e308, 1e308, 0.0], False),
    ("pose", np.array([1e308, 1e308, -1e308]), False),
    ("pose", [m.MAX_ABS_VALUE, -m.MAX_ABS_VALUE, 0.0], True),
    ("pose", [m.MAX_ABS_VALUE * (1 + 2**-52), 0.0, 0.0], False),
    ("pose", [1, 2, 3], True),  # ints: full path
    ("pose", (1.0, 2.0, 3.0), True),
    ("pose", [np.float64(1.0), np.float32(2.0), np.int64(3)], True),
    ("pose", np.arange(3, dtype=np.int64), True),
    ("pose", np.arange(3, dtype=">f8"), True),
    ("pose", np.arange(6.0)[::-2], True),  # non-contiguous view
    ("pose", np.arange(3, dtype=np.float32), True),
    ("pose", np.array([0.0, math.nan, 0.0]), False),
    ("pose", [0.0, 0.0, -math.inf], False),
    ("pose", np.array([True, False, True]), False),
    ("pose", np.array([1j, 0, 0]), False),
    ("pose", [0.0, 0.0, 10**400], False),
    ("slip_measured", [0.0, -0.0], True),
    ("slip_measured", [0.0, 1 - 2**-53], True),
    ("slip_measured", np.array([0.0, 1.0]), False),  # open upper bound
    ("slip_measured", [0.0, -5e-324], False),
    ("V_applied", [100.0, -100.0], True),
    ("V_applied", np.array([100.00000000000001, 0.0]), False),
]


@pytest.mark.parametrize("field, value, accepted", ARRAY_EDGES)
def test_array_edges(field, value, accepted):
    if not accepted:
        with pytest.raises(MessageError) as info:
            _state(**{field: value})
        assert info.value.field == field
        return
    s = _state(**{field: value})
    arr = getattr(s, field)
    assert type(arr) is np.ndarray and arr.dtype == np.float64 and not arr.flags.writeable
    assert np.array_equal(arr, np.array(value, dtype=np.float64))
    assert np.array_equal(np.signbit(arr), np.signbit(np.array(value, dtype=np.float64)))
    assert m.decode(m.encode(s)) == s


def test_arrays_are_copies():
    pose = np.array([1.0, 2.0, 3.0])
    s = _state(pose=pose)
    pose[0] = 9.0
    assert s.pose[0] == 1.0


def test_subclass_fields_are_checked():
    class Tagged(m.State, tag="test.Tagged", kw_only=True):
        tag: Annotated[str, msgspec.Meta(pattern="^[a-z]+$")]

    kw = _fields(_state())
    assert Tagged(**kw, tag="fine").tag == "fine"
    with pytest.raises(MessageError) as info:
        Tagged(**kw, tag="Not A Token")
    assert info.value.field == "tag"
    with pytest.raises(MessageError) as info:
        Tagged(**{**kw, "seq": -1}, tag="fine")
    assert info.value.field == "seq"


def test_replace_checks_the_new_message():
    s = _state()
    assert m.replace(s, k=4).k == 4 and m.replace(s, k=4).pose is not None
    with pytest.raises(MessageError) as info:
        m.replace(s, pose=[0.0, math.nan, 0.0])
    assert info.value.field == "pose"


# ----- fuzzing: only MessageError, ever -----------------------------------------------------

_FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=20)
)
_values = st.recursive(
    _scalars,
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5)
    ),
    max_leaves=20,
)


@_FUZZ
@given(st.binary(max_size=512))
def test_fuzz_random_bytes(data):
    try:
        m.decode(data)
    except MessageError:
        pass


@_FUZZ
@given(_values)
def test_fuzz_random_msgpack(value):
    try:
        m.decode(msgpack.packb(value, use_bin_type=True))
    except MessageError:
        pass


_field_names = st.sampled_from(sorted({f for s in SAMPLES.values() for f in s.to_dict()}))


@_FUZZ
@given(st.sampled_from(sorted(SAMPLES)), st.dictionaries(_field_names, _values, max_size=4))
def test_fuzz_mutated_messages(name, changes):
    obj = SAMPLES[name].to_dict()
    obj.update(changes)
    try:
        back = m.decode(msgpack.packb(obj, use_bin_type=True))
    except MessageError:
        return
    assert type(back) is type(SAMPLES[name])
    m.encode(back)  # anything accepted can be sent again


@_FUZZ
@given(
    st.sampled_from(sorted(SAMPLES)), st.integers(min_value=0, max_value=400), st.binary(max_size=4)
)
def test_fuzz_corrupted_bytes(name, pos, junk):
    data = bytearray(m.encode(SAMPLES[name]))
    pos = pos % (len(data) + 1)
    data[pos : pos + len(junk)] = junk
    try:
        m.decode(bytes(data))
    except MessageError:
        pass


# ----------------------------------------------------------------------------- hardening
def _pack_pairs(pairs) -> bytes:
    """A msgpack map written pair by pair (so a key may appear twice)."""
    packer = msgpack.Packer(use_bin_type=True)
    return packer.pack_map_header(len(pairs)) + b"".join(packer.pack(x) for p in pairs for x in p)


def test_duplicate_map_keys_are_refused():
    """msgpack keeps the last of two equal keys, another reader may keep the first: the same
    bytes would be two different commands. Refused, at the top level and nested."""
    obj = SAMPLES["Command"].to_dict()
    pairs = list(obj.items())
    assert m.decode(_pack_pairs(pairs)) == SAMPLES["Command"]
    twice = [*pairs, ("V", [50.0, 50.0])]
    with pytest.raises(MessageError, match="more than once") as info:
        m.decode(_pack_pairs(twice))
    assert info.value.field == "payload"
    # 17+ entries: a map16 header
    run = SAMPLES["RunInfo"].to_dict()
    run["scenario"] = {f"f{i}": i for i in range(20)}
    nested = [(k, v) for k, v in run.items() if k != "scenario"]
    packer = msgpack.Packer(use_bin_type=True)
    scen = packer.pack_map_header(21) + b"".join(
        packer.pack(x) for p in [*run["scenario"].items(), ("f3", 99)] for x in p
    )
    data = packer.pack_map_header(len(nested) + 1) + b"".join(
        packer.pack(x) for p in nested for x in p
    )
    data += packer.pack("scenario") + scen
    with pytest.raises(MessageError, match="more than once"):
        m.decode(data)
    big = {**SAMPLES["State"].to_dict(), **{}}
    assert m.decode(msgpack.packb(big)) == SAMPLES["State"]


ABSURD = [
    ("Command", "e", [0.0, 1e308, 0.0]),
    ("Command", "u", [1e7, 0.0]),
    ("Command", "step_time_ms", 1e308),
    ("Command", "k", 2**63 - 1),
    ("State", "k", 2**63 - 1),
    ("State", "pose", [1e9, 0.0, 0.0]),
    ("State", "t", 1e300),
    ("Diagnostics", "qp_time_ms", 1e308),
    ("Diagnostics", "tube_support", [1e308]),
    ("Diagnostics", "qp_iterations", 2**62),
]


@pytest.mark.parametrize("name, field, value", ABSURD)
def test_values_far_outside_what_the_system_allows_are_refused(name, field, value):
    obj = SAMPLES[name].to_dict()
    obj[field] = value
    with pytest.raises(MessageError, match=r"Expected `(int|float)` (<=|>=)") as info:
        m.decode(msgpack.packb(obj, use_bin_type=True))
    assert info.value.field == field


def _packed(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def test_generic_state_may_leave_out_its_defaulted_fields():
    """An outside plant sends only what it has: the defaults fill the rest."""
    got = m.decode(_packed({"_t": "tubempc.SystemState", "_v": 2, "robot": "a0", "seq": 0,
                            "stamp_ns": 5, "k": 3, "t": 0.3, "x": [1.0, 2.0], "theta": [0.5]}))
    assert isinstance(got, m.SystemState)
    assert got.status == "ok" and got.run == "" and got.ref_k == -1
    assert got.theta_preview.size == 0 and got.u_applied.size == 0
    np.testing.assert_array_equal(got.x, [1.0, 2.0])


@pytest.mark.parametrize(
    "drop, field",
    [("x", "x"), ("theta", "theta"), ("k", "k"), ("robot", "robot"), ("stamp_ns", "stamp_ns")],
)
def test_generic_state_needs_its_required_fields(drop, field):
    d = SAMPLES["SystemState"].to_dict()
    del d[drop]
    with pytest.raises(MessageError) as ei:
        m.decode(_packed(d))
    assert ei.value.field == field


@pytest.mark.parametrize(
    "over, field",
    [
        ({"x": [1.0, float("nan")]}, "x"),
        ({"x": [1e7]}, "x"),
        ({"u": [True]}, "u"),
        ({"_v": 1}, "_v"),
        ({"status": "Bad Status"}, "status"),
    ],
)
def test_generic_messages_are_checked_on_decode(over, field):
    base = SAMPLES["SystemCommand"].to_dict() if "u" in over or "status" in over else \
        SAMPLES["SystemState"].to_dict()
    base.update(over)
    with pytest.raises(MessageError) as ei:
        m.decode(_packed(base))
    assert ei.value.field == field


def test_equality_and_inequality_agree():
    a, b = _state(), _state()
    assert a == b and not (a != b)
    c = _state(k=4)
    assert a != c and not (a == c)
    assert a != SAMPLES["Command"]


def test_register_refuses_what_would_break_the_wire():
    class Defaulted(m.Message, tag="test.Defaulted", kw_only=True):
        SCHEMA: ClassVar[str] = "test.Defaulted"
        seq: int = 0  # a default hides a key left out or given twice

    with pytest.raises(MessageError, match="must be required") as info:
        m.register(Defaulted)
    assert info.value.field == "seq"

    class Mistagged(m.Message, tag="test.Other", kw_only=True):
        SCHEMA: ClassVar[str] = "test.Mistagged"
        seq: int

    with pytest.raises(MessageError, match="tag must be its SCHEMA"):
        m.register(Mistagged)

    class Clash(m.Message, tag="tubempc.State", kw_only=True):
        SCHEMA: ClassVar[str] = "tubempc.State"
        seq: int

    with pytest.raises(MessageError, match="already another class"):
        m.register(Clash)
    assert m.MESSAGE_TYPES["tubempc.State"] is m.State


def test_the_plant_s_arrival_stamp_is_optional_and_stays_off_the_wire_until_given():
    """``applied_ns`` (issue 24: latency from the plant's side): a state without it has the
    bytes it always had and reads 0; given, it round-trips; out of bounds it is refused by
    name; a version 1 payload cannot carry it."""
    plain = _state()
    assert plain.arrival_ns == 0 and b"applied_ns" not in m.encode(plain)
    stamped = m.with_arrival(_state(), 1_700_000_000_123_456_789)
    back = m.decode(m.encode(stamped), m.State)
    assert back.arrival_ns == 1_700_000_000_123_456_789 == back.applied_ns
    assert m.with_arrival(_state(), 0).arrival_ns == 0  # 0: left out
    doc = msgpack.unpackb(m.encode(stamped))
    for bad in (-1, 2**63, 0.5, True):
        with pytest.raises(MessageError) as info:
            m.decode(msgpack.packb({**doc, "applied_ns": bad}), m.State)
        assert info.value.field == "applied_ns"
    v1 = {k: v for k, v in doc.items() if k not in ("run", "applied", "ref_k")}
    with pytest.raises(MessageError, match="version 2 field 'applied_ns'"):
        m.decode(msgpack.packb({**v1, "_v": 1}), m.State)
    with pytest.raises(MessageError):
        m.with_arrival(_state(), -5)
