"""The live viewer: `tubempc demo --foxglove` watched by a real Foxglove WebSocket client (the
`websockets` package speaking foxglove.websocket.v1), from the first step to the last."""

import asyncio
import base64
import json
import struct
import subprocess
import threading
import time
import types

import pytest
import zenoh
from foxglove_proto import decode

from services import bus
from services import foxglove as viewer
from services.launcher import free_port, service_argv
from tubempc.loop.intake import Intake

SUBPROTOCOL = "foxglove.sdk.v1"
"""What the foxglove-sdk 0.30 server speaks: the same protocol as foxglove.websocket.v1 under a
new name (it refuses a client that offers the old name only, see the test below)."""
OLD_SUBPROTOCOL = "foxglove.websocket.v1"
MESSAGE_DATA = 0x01  # binary opcode: subscription id (u32 LE), log time (u64 LE), payload


async def _watch(port: int, *, until_done: str, timeout_s: float) -> dict:
    """Connect (retrying until the server is up), subscribe to every channel advertised (also
    those advertised later), and collect messages until the server goes away (at most 5 s
    after a State with status "done" arrived on ``until_done``) or ``timeout_s`` passes."""
    import websockets

    deadline = time.monotonic() + timeout_s
    ws = None
    while ws is None:
        try:
            ws = await websockets.connect(
                f"ws://127.0.0.1:{port}",
                subprotocols=[OLD_SUBPROTOCOL, SUBPROTOCOL],
                max_size=None,
                open_timeout=5,
            )
        except (TimeoutError, OSError, websockets.InvalidHandshake):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    got = {"subprotocol": ws.subprotocol, "server_info": None, "channels": {}, "messages": {}}
    subs: dict[int, dict] = {}
    next_sub = 1
    try:
        while time.monotonic() < deadline:
            try:
                left = max(0.1, deadline - time.monotonic())
                frame = await asyncio.wait_for(ws.recv(), timeout=left)
            except (TimeoutError, websockets.ConnectionClosed):
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    got["server_info"] = msg
                elif msg["op"] == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        got["channels"][ch["id"]] = ch
                        subs[next_sub] = ch
                        new.append({"id": next_sub, "channelId": ch["id"]})
                        next_sub += 1
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if frame[0] != MESSAGE_DATA:
                continue
            sub_id, log_ns = struct.unpack_from("<IQ", frame, 1)
            ch = subs[sub_id]
            payload = bytes(frame[13:])
            got["messages"].setdefault(ch["topic"], []).append((log_ns, payload))
            if ch["topic"] == until_done and json.loads(payload).get("status") == "done":
                # the rest of that step (its scene follows its JSON) until the server closes
                deadline = min(deadline, time.monotonic() + 5.0)
    finally:
        await ws.close()
    return got


def _decoded(got: dict, topic: str) -> list:
    """The messages of ``topic``, decoded by the schema its advertisement carried."""
    ch = next(c for c in got["channels"].values() if c["topic"] == topic)
    if ch["encoding"] == "json":
        return [json.loads(p) for _t, p in got["messages"].get(topic, [])]
    assert ch["encoding"] == "protobuf" and ch.get("schemaEncoding", "protobuf") == "protobuf"
    fds = base64.b64decode(ch["schema"])
    return [decode(ch["schemaName"], fds, p) for _t, p in got["messages"].get(topic, [])]


def _watched_demo(out, run_args: list[str], until_done: str) -> tuple[dict, dict]:
    """Run `tubempc demo` (``run_args``) with its live viewer while a client watches it:
    ``(what the client got, the demo's result)``."""
    port = free_port()
    demo = subprocess.Popen(
        service_argv("demo", *run_args, "--out", str(out), "--no-report", "--foxglove",
                     f"127.0.0.1:{port}", "--foxglove-wait", "60", "--json", "--timeout", "240"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        got = asyncio.run(_watch(port, until_done=until_done, timeout_s=180))
        stdout, stderr = demo.communicate(timeout=240)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait(10)
    assert demo.returncode == 0, stderr[-3000:]
    return got, json.loads(stdout)


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_a_foxglove_client_watches_a_demo_from_the_first_step_to_the_last(tmp_path):
    got, result = _watched_demo(tmp_path / "demo", ["--scenario", "smoke"], "tubempc/r0/state")
    assert got["subprotocol"] == SUBPROTOCOL and got["server_info"]["name"] == "tubempc"
    advertised = {c["topic"]: c["schemaName"] for c in got["channels"].values()}
    for topic, schema in {"/tf": "foxglove.FrameTransforms",
                          "/foxglove/path": "foxglove.SceneUpdate",
                          "/foxglove/r0/scene": "foxglove.SceneUpdate",
                          "/foxglove/r0/poses": "foxglove.PosesInFrame",
                          "/foxglove/log": "foxglove.Log",
                          "tubempc/r0/state": "tubempc.State",
                          "tubempc/r0/cmd": "tubempc.Command"}.items():  # fmt: skip
        assert advertised.get(topic) == schema, topic
    # every step, from the first to the last ("done"), as JSON and as a transform
    states = _decoded(got, "tubempc/r0/state")
    steps = result["metrics"]["steps"]
    assert [s["k"] for s in states] == list(range(steps + 1))
    assert states[-1]["status"] == "done"
    tfs = _decoded(got, "/tf")
    robot = [t for tf in tfs for t in tf.transforms if t.child_frame_id == "r0"]
    assert len(robot) == len(states)
    for t, s in zip(robot, states):
        assert t.parent_frame_id == "world"
        assert (t.translation.x, t.translation.y) == (s["pose"][0], s["pose"][1])
    xs = {(t.translation.x, t.translation.y) for t in robot}
    assert len(xs) == len(robot)  # the robot moves: every pose differs
    # the scene: the robot's body at every state, its tube at every step, the reference path
    scenes = _decoded(got, "/foxglove/r0/scene")
    bodies = [e for s in scenes for e in s.entities if e.id == "body"]
    tubes = [e for s in scenes for e in s.entities if e.id == "tube"]
    assert [b.texts[0].text for b in bodies] == [f"r0 k={s['k']}" for s in states]
    assert all(b.frame_id == "r0" and len(b.cubes) == 3 for b in bodies)
    assert len(tubes) == steps and all(len(t.lines) == 3 for t in tubes)
    assert len({tuple((p.x, p.y) for p in t.lines[1].points) for t in tubes}) == steps
    path = _decoded(got, "/foxglove/path")
    assert path and path[0].entities[0].id == "reference_path"
    assert len(path[0].entities[0].lines[0].points) == steps + 1
    logs = _decoded(got, "/foxglove/log")
    assert any(x.name == "plant" and x.message.startswith("started") for x in logs)
    # the service's own account
    stats = result["foxglove"]
    assert stats["dropped"] == 0 and stats["invalid"] == 0 and stats["seq_gaps"] == 0
    assert stats["subscriptions"] >= len(advertised) - 5  # (some advertised after our count)
    assert stats["channels"]["/tf"] == len(states)
    assert result["services"]["foxglove"]["exit"] == 0


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_a_foxglove_client_watches_a_systems_demo_with_its_own_names_and_layout(tmp_path):
    """The live viewer of a 4-state system's run: its plots channels advertised before step 0
    (named after the system's states and inputs, valid against their own JSON Schemas), every
    step drawn, and the demo's layout reads only numbers the viewer sent."""
    import jsonschema

    from tubempc.analysis.layout import placed_panels, plot_paths

    out = tmp_path / "demo"
    got, result = _watched_demo(out, ["--system", "vehicle", "--steps", "12"], "tubempc/a0/state")
    advertised = {c["topic"]: c for c in got["channels"].values()}
    schemas = {t: c["schemaName"] for t, c in advertised.items()}
    for topic, schema in {"/foxglove/a0/states": "tubempc.foxglove.SystemStates",
                          "/foxglove/a0/inputs": "tubempc.foxglove.SystemInputs",
                          "/foxglove/a0/bounds": "tubempc.foxglove.SystemBounds",
                          "/foxglove/log": "foxglove.Log",
                          "tubempc/a0/state": "tubempc.SystemState",
                          "tubempc/a0/cmd": "tubempc.SystemCommand"}.items():  # fmt: skip
        assert schemas.get(topic) == schema, topic
    assert "/tf" not in schemas and "/foxglove/a0/scene" not in schemas  # (no robot's scene)
    steps = result["metrics"]["steps"]
    states = _decoded(got, "/foxglove/a0/states")
    assert [s["k"] for s in states] == list(range(steps + 1))
    names = ["e_y", "de_y", "e_psi", "de_psi"]
    assert list(states[0]["x"]) == names and list(states[0]["dx"]) == names
    for topic in ("/foxglove/a0/states", "/foxglove/a0/inputs", "/foxglove/a0/bounds"):
        schema = json.loads(advertised[topic]["schema"])
        for obj in _decoded(got, topic):
            jsonschema.validate(obj, schema)
    assert len(_decoded(got, "/foxglove/a0/bounds")) == steps
    # the demo wrote the run's own layout, and every plot in it reads a number sent live
    layout = json.loads((out / "foxglove-layout.json").read_text())
    assert result["foxglove_layout"] == str(out / "foxglove-layout.json")
    for value in plot_paths(layout):
        topic, _, rest = value.partition(".")
        assert topic in advertised, value
        for obj in _decoded(got, topic):
            for part in rest.split("."):
                obj = obj[part]
            assert isinstance(obj, float), value
    assert placed_panels(layout) == set(layout["configById"])
    assert result["foxglove"]["invalid"] == 0 and result["foxglove"]["dropped"] == 0


def test_the_zenoh_callback_only_queues_and_drops_beyond_its_bound():
    intake = Intake(3, queue_max_bytes=0, key_max_bytes=0)  # the viewer's: samples only
    for i in range(10):
        sample = types.SimpleNamespace(key_expr=f"tubempc/r0/state{i}", payload=zenoh.ZBytes(b"x"),
                                       kind=zenoh.SampleKind.PUT, timestamp=None)
        intake(bus.Received(sample))
    assert intake.received == 10 and intake.dropped == 7 and intake.queue.qsize() == 3
    assert intake.queue.get()[0] == "tubempc/r0/state0"  # the oldest kept, the newest dropped


def test_the_converter_keeps_the_message_it_decoded():
    from tubempc.analysis.scene import SceneConverter
    from tubempc.wire import messages as m

    conv = SceneConverter()
    st = m.State(robot="r0", seq=7, stamp_ns=1, k=0, t=0.0, pose=[0, 0, 0],
                 slip_measured=[0, 0], V_applied=[0, 0], status="ok")  # fmt: skip
    conv.convert("tubempc/r0/state", m.encode(st), 10)
    assert conv.last == st
    with pytest.raises(m.MessageError):
        conv.convert("tubempc/r0/state", b"junk", 11)
    assert conv.last is None


@pytest.mark.network
def test_a_port_in_use_is_one_line_of_error(capsys):
    import socket

    from services.cli import main

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        code = main(["foxglove", "--port", str(port), "--mode", "peer"])
    assert code == 1
    err = capsys.readouterr().err
    assert "cannot serve Foxglove on 127.0.0.1" in err and "in use" in err


def test_host_port():
    assert viewer.parse_host_port("8765") == ("127.0.0.1", 8765)
    assert viewer.parse_host_port("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert viewer.parse_host_port("[::1]:9000") == ("::1", 9000)
    for bad in ("", "x", ":80", "127.0.0.1:99999", "host:port"):
        with pytest.raises(ValueError):
            viewer.parse_host_port(bad)


def test_demo_and_foxglove_command_lines(capsys):
    from services.cli import build_parser, main
    from services.launcher import DemoOptions

    args = build_parser().parse_args(["demo", "--foxglove", "9000", "--foxglove-wait", "5"])
    opt = DemoOptions.from_args(args)
    assert opt.foxglove == ("127.0.0.1", 9000) and opt.foxglove_wait_s == 5.0
    assert DemoOptions.from_args(build_parser().parse_args(["demo"])).foxglove is None
    with pytest.raises(SystemExit) as e:
        main(["demo", "--foxglove", "host:port"])
    assert e.value.code == 2 and "[HOST:]PORT" in capsys.readouterr().err
    args = build_parser().parse_args(["foxglove", "--connect", "tcp/127.0.0.1:7447"])
    assert (args.host, args.port, args.wait_viewer) == ("127.0.0.1", 8765, 0.0)


async def _stall(port: int, done: threading.Event, timeout_s: float) -> dict:
    """A client that subscribes to every channel advertised at first, then reads nothing
    until ``done`` (a viewer that froze)."""
    import websockets

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                          max_size=None, open_timeout=5)  # fmt: skip
            break
        except (TimeoutError, OSError, websockets.InvalidHandshake):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    channels = 0
    try:
        while channels == 0 and time.monotonic() < deadline:
            msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=10))
            if msg["op"] == "advertise":
                subs = [{"id": i + 1, "channelId": c["id"]} for i, c in enumerate(msg["channels"])]
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                channels = len(subs)
        while not done.is_set() and time.monotonic() < deadline:
            await asyncio.sleep(0.1)  # read nothing: the server's backlog for us fills
    finally:
        ws.transport.abort()
    return {"channels": channels}


@pytest.mark.network
@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_a_frozen_viewer_costs_the_loop_no_step(tmp_path):
    """A client that stops reading: the server drops its oldest messages (a small backlog), the
    run completes every step with a command answering it, and nothing waits on the viewer."""
    import threading

    from services.launcher import DemoOptions, run_demo

    port = free_port()
    done = threading.Event()
    box = {}

    def demo():
        try:
            box["result"] = run_demo(DemoOptions(
                scenario="challenging", out=str(tmp_path / "demo"), timeout_s=300, report=False,
                foxglove=("127.0.0.1", port), foxglove_wait_s=60,
                extra_args={"foxglove": ["--backlog", "16"]}))  # fmt: skip
        finally:
            done.set()

    t = threading.Thread(target=demo, daemon=True)
    t.start()
    client = asyncio.run(_stall(port, done, timeout_s=400))
    t.join(60)
    result = box["result"]
    assert result["ok"], result.get("error")
    assert client["channels"] > 10
    met = result["metrics"]
    from tubempc.analysis.load import load
    from tubempc.scenario import build_reference, load_scenario

    assert met["steps"] == len(build_reference(load_scenario("challenging"))) - 1
    assert met["infeasible_steps"] == 0
    r0 = load(result["recording"]).summary()["per_robot"]["r0"]
    assert r0["unanswered_steps"] == [] and r0["safe_stop_steps"] == []
    stats = result["foxglove"]
    assert stats["subscriptions"] == client["channels"] and stats["dropped"] == 0
    assert stats["sent"] > 16 * client["channels"]  # far more than the backlog could hold
