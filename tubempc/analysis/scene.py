"""Recorded messages → Foxglove messages: one conversion for the export and the live viewer.

:class:`SceneConverter` turns each tubempc message (the bytes of a recording or of a Zenoh
sample, with its log time) into the messages Foxglove shows, in Foxglove's well-known schemas
(the typed messages of the ``foxglove-sdk`` package, which encodes them as protobuf):

============================  ============================  =====================================
topic                         schema                        what
============================  ============================  =====================================
``/tf``                       ``foxglove.FrameTransforms``  ``world`` → ``<robot>`` (measured
                                                            pose) and ``world`` →
                                                            ``<robot>/reference``, per state
``/foxglove/path``            ``foxglove.SceneUpdate``      the reference path (a line), again
                                                            every ``path_period_s``
``/foxglove/<robot>/scene``   ``foxglove.SceneUpdate``      ``body``: the robot (tracks, hull,
                                                            heading), per state; ``tube``: the
                                                            tightened set ``Ẽ_N = E ⊖ R_N`` and
                                                            ``E`` drawn around the reference
                                                            pose, the tube ``R_N`` around the
                                                            nominal position, per Diagnostics;
                                                            ``nominal_prediction``: the QP's
                                                            nominal states over the horizon
``/foxglove/<robot>/poses``   ``foxglove.PosesInFrame``     the last ``trail`` measured poses
``/foxglove/<robot>/reference``  ``foxglove.PosesInFrame``  the reference poses ``k .. k+N``
``/foxglove/<robot>/bounds``  ``tubempc.foxglove.Bounds``   JSON for plots: the bounds of ``E``
                                                            and of ``Ẽ_N``, ``±v_max``, the tube
                                                            size, per Diagnostics
``/foxglove/log``             ``foxglove.Log``              every Event
(each recorded key)           (its tubempc schema)          the message itself as JSON
                                                            (``jsonschema`` schemas), as
                                                            :mod:`tubempc.analysis.export` wrote
                                                            before
============================  ============================  =====================================

A set in error coordinates becomes positions in the world: the error is in the robot frame,
``e_xy = R(θ)ᵀ (p_ref - p)``, so the robot positions whose error lies in a set ``S`` are
``p_ref - R(θ) S`` (θ the measured heading of that step, the reference heading if the state was
not seen). The geometry needs the scenario (the reference, ``E``, ``v_max``, the track width):
it comes from the run's ``RunInfo`` or is given. Without it (a recording of another system, or
a viewer started mid-run without ``--scenario``) only the JSON channels and the log are written.
The recording holds the nominal state ``z_k`` of each step, not the nominal prediction over the
horizon, so the scene shows the nominal position only.

:class:`FoxgloveSink` logs what the converter returns on the channels of one
``foxglove.Context`` (an MCAP writer's or a WebSocket server's). Nothing here imports Zenoh.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import foxglove
import numpy as np
from foxglove import channels as fch
from foxglove import messages as fm

from .. import kinds
from ..errors import MessageError, ScenarioError
from ..robot.error import error_box, error_to_world
from ..scenario import Scenario, build_reference, scenario_from_dict
from ..wire import keys
from ..wire import messages as m
from ..wire.recording import INVALID_SCHEMA, INVALID_TOPIC
from .jsonview import INVALID_JSON_SCHEMA, to_json_object

__all__ = [
    "WORLD",
    "TF_TOPIC",
    "PATH_TOPIC",
    "LOG_TOPIC",
    "BOUNDS_SCHEMA",
    "BOUNDS_JSON_SCHEMA",
    "scene_topic",
    "poses_topic",
    "reference_topic",
    "bounds_topic",
    "robot_topics",
    "FoxgloveOut",
    "SceneConverter",
    "FoxgloveSink",
    "json_schema_bytes",
    "WELL_KNOWN",
]

WORLD = "world"
"""The fixed frame every pose and path is in."""
TF_TOPIC = "/tf"
PATH_TOPIC = "/foxglove/path"
LOG_TOPIC = "/foxglove/log"
BOUNDS_SCHEMA = "tubempc.foxglove.Bounds"

SCENE_UPDATE = "foxglove.SceneUpdate"
FRAME_TRANSFORMS = "foxglove.FrameTransforms"
POSES_IN_FRAME = "foxglove.PosesInFrame"
LOG = "foxglove.Log"
JSON = "json"

WELL_KNOWN = (FRAME_TRANSFORMS, SCENE_UPDATE, POSES_IN_FRAME, LOG)
"""The Foxglove schemas the converter writes (besides the JSON ones)."""


def scene_topic(robot: str) -> str:
    """``/foxglove/<robot>/scene``: the robot's body and its tube (SceneUpdate)."""
    return f"/foxglove/{robot}/scene"


def poses_topic(robot: str) -> str:
    """``/foxglove/<robot>/poses``: the measured poses, the last ``trail`` (PosesInFrame)."""
    return f"/foxglove/{robot}/poses"


def reference_topic(robot: str) -> str:
    """``/foxglove/<robot>/reference``: the reference poses over the horizon (PosesInFrame)."""
    return f"/foxglove/{robot}/reference"


def bounds_topic(robot: str) -> str:
    """``/foxglove/<robot>/bounds``: bounds for the plots (JSON, :data:`BOUNDS_JSON_SCHEMA`)."""
    return f"/foxglove/{robot}/bounds"


def robot_topics(robot: str) -> dict[str, str]:
    """topic → schema of the per-robot Foxglove channels."""
    return {
        scene_topic(robot): SCENE_UPDATE,
        poses_topic(robot): POSES_IN_FRAME,
        reference_topic(robot): POSES_IN_FRAME,
        bounds_topic(robot): BOUNDS_SCHEMA,
    }


def _vec3(desc: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
            "description": desc}  # fmt: skip


BOUNDS_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": BOUNDS_SCHEMA,
    "description": "Bounds to plot beside one step's errors, commands and tube (per Diagnostics).",
    "type": "object",
    "properties": {
        "robot": {"type": "string"},
        "k": {"type": "integer", "minimum": 0, "description": "step index"},
        "e_max": _vec3("upper bounds of E (e_x, e_y, e_theta) [m, m, rad]"),
        "e_min": _vec3("lower bounds of E [m, m, rad]"),
        "tightened_max": _vec3("upper bounds of the tightened set E ⊖ R_N [m, m, rad]"),
        "tightened_min": _vec3("lower bounds of the tightened set E ⊖ R_N [m, m, rad]"),
        "tube": _vec3("half-size of the tube R_N per axis: max of its support along ±e_i"),
        "v_max": {"type": "number", "description": "track velocity bound [m/s]"},
        "v_min": {"type": "number", "description": "-v_max [m/s]"},
    },
    "required": ["robot", "k"],
    "additionalProperties": False,
}
"""JSON Schema of the ``/foxglove/<robot>/bounds`` messages (the bounds of ``E`` and ``v_max``
only when the scenario is known, the tightened set and the tube only for 3-D error systems)."""


def json_schema_bytes(name: str) -> bytes:
    """The JSON Schema (as bytes) of a JSON channel's schema name."""
    if name == INVALID_SCHEMA:
        schema = INVALID_JSON_SCHEMA
    elif name == BOUNDS_SCHEMA:
        schema = BOUNDS_JSON_SCHEMA
    else:
        schema = m.schema_json(m.MESSAGE_TYPES[name])
    return json.dumps(schema, sort_keys=True).encode()


@dataclass(frozen=True)
class FoxgloveOut:
    """One message for Foxglove.

    topic : channel topic. schema : a Foxglove schema of :data:`WELL_KNOWN`, or the JSON schema
    name (``tubempc.State``, ...) of a JSON channel. message : the SDK message, or the JSON text
    (bytes). log_time_ns : the log time of the message it came from.
    """

    topic: str
    schema: str
    message: Any
    log_time_ns: int
    json_schema: bytes | None = None
    """The JSON Schema of a JSON channel whose schema is the run's own (a system's plots)."""

    @property
    def is_json(self) -> bool:
        return self.schema not in WELL_KNOWN


def _json_bytes(obj: dict) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _time(ns: int) -> fm.Timestamp:
    return fm.Timestamp(int(ns) // 1_000_000_000, int(ns) % 1_000_000_000)


def _quat_z(theta: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def _pose(x: float, y: float, theta: float, z: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(z)),
                   orientation=_quat_z(float(theta)))  # fmt: skip


def _color(r: float, g: float, b: float, a: float = 1.0) -> fm.Color:
    return fm.Color(r=r, g=g, b=b, a=a)


_PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.40, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76)]  # fmt: skip


def _robot_color(robot: str) -> tuple[float, float, float]:
    digits = "".join(c for c in robot if c.isdigit())
    i = int(digits[-6:]) if digits else sum(map(ord, robot))
    return _PALETTE[i % len(_PALETTE)]


_LOG_LEVELS = {
    "error": fm.LogLevel.Error,
    "service_died": fm.LogLevel.Error,
    "service_hung": fm.LogLevel.Error,
    "fault": fm.LogLevel.Warning,
    "safe_stop": fm.LogLevel.Warning,
    "peer_lost": fm.LogLevel.Warning,
    "rejected": fm.LogLevel.Warning,
    "dropped": fm.LogLevel.Warning,
    "design_mismatch": fm.LogLevel.Warning,
    "design_cached": fm.LogLevel.Warning,
    "restart": fm.LogLevel.Warning,
}


def _loop(points: np.ndarray, color: fm.Color, thickness: float, z: float) -> fm.LinePrimitive:
    return fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineLoop,
        thickness=thickness,
        scale_invariant=False,
        points=[fm.Point3(x=float(x), y=float(y), z=z) for x, y in points],
        color=color,
    )


class SceneConverter:
    """Turns tubempc messages into Foxglove messages (see the module docstring).

    scenario : the run's scenario, if known before its ``RunInfo`` arrives (a later RunInfo
        replaces it). trail : measured poses kept per robot for ``/foxglove/<robot>/poses``.
    path_period_s : the reference path is sent again when this much log time has passed (a
        viewer that joins late, or seeks in a file, still gets it). json : also return each
        message as JSON on its own topic.

    Stateful (the last state of each robot, the trail), not thread-safe: one converter per
    stream of messages, in log-time order.
    """

    def __init__(
        self,
        scenario: Scenario | None = None,
        *,
        trail: int = 200,
        path_period_s: float = 1.0,
        json: bool = True,
    ):
        self.trail = int(trail)
        self.path_period_ns = int(path_period_s * 1e9)
        self.json = json
        self.scenario: Scenario | None = None
        self._ref_pose: np.ndarray | None = None
        self._path_sent_ns: int | None = None
        self._states: dict[str, m.State] = {}
        self._trails: dict[str, deque] = {}
        self.robots: list[str] = []
        self.spec = None
        """The run's kind, when told (:meth:`know`)."""
        self.plots = None
        """The plots of the run's kind (its spec's ``foxglove_plots()``: a system's named
        states, inputs and bounds), once its RunInfo is seen."""
        self.last: m.Message | None = None
        """The message the last :meth:`convert` decoded (None for an ``/_invalid`` record)."""
        if scenario is not None:
            self.set_scenario(scenario)

    # ------------------------------------------------------------------ state
    def set_scenario(self, scenario: Scenario) -> None:
        """Use ``scenario`` for the geometry (reference, E, v_max, track width)."""
        self.scenario = scenario
        self._ref_pose = np.asarray(build_reference(scenario).pose, float)
        self._path_sent_ns = None

    @property
    def has_scene(self) -> bool:
        """True when the geometry is known (3-D channels are written)."""
        return self.scenario is not None

    def _ref_at(self, k: int) -> np.ndarray | None:
        if self._ref_pose is None or len(self._ref_pose) == 0:
            return None
        return self._ref_pose[min(max(int(k), 0), len(self._ref_pose) - 1)]

    # ------------------------------------------------------------------ conversion
    def convert(self, topic: str, data: bytes, log_time_ns: int) -> list[FoxgloveOut]:
        """The Foxglove messages of one recorded message. Raises
        :class:`~tubempc.errors.MessageError` if the payload does not decode."""
        out: list[FoxgloveOut] = []
        self.last = None
        if topic == INVALID_TOPIC:
            name, obj = to_json_object(topic, data)
            if self.json:
                out.append(FoxgloveOut(topic, name, _json_bytes(obj), log_time_ns))
            return out
        msg = self.last = m.decode(data)
        if self.json:
            out.append(FoxgloveOut(topic, msg.SCHEMA, _json_bytes(msg.to_dict()), log_time_ns))
        if isinstance(msg, m.RunInfo):
            self._on_run_info(msg)
        elif isinstance(msg, m.Event):
            out.append(self._log(msg, log_time_ns))
        if self.plots is not None:
            for topic_, schema, obj in self.plots.convert(msg):
                out.append(FoxgloveOut(topic_, schema, _json_bytes(obj), log_time_ns,
                                       self.plots.schema_bytes(schema)))  # fmt: skip
            return out  # (the robot's scene and bounds are not this run's)
        if self.has_scene:
            if isinstance(msg, m.State):
                out += self._on_state(msg, log_time_ns)
            elif isinstance(msg, m.Diagnostics):
                out += self._on_diag(msg, log_time_ns)
            last = self._path_sent_ns
            if last is None or log_time_ns - last >= self.path_period_ns:
                out.append(self.path_update(log_time_ns))
        elif isinstance(msg, m.Diagnostics):
            b = self._bounds(msg)
            out.append(FoxgloveOut(bounds_topic(msg.robot), BOUNDS_SCHEMA, _json_bytes(b),
                                   log_time_ns))  # fmt: skip
        return out

    def convert_many(self, items: Iterable[tuple[str, bytes, int]]) -> Iterable[FoxgloveOut]:
        """:meth:`convert` over ``(topic, data, log_time_ns)``; undecodable ones are skipped."""
        for topic, data, log_ns in items:
            try:
                yield from self.convert(topic, data, log_ns)
            except MessageError:
                continue

    def prime(self, info: m.RunInfo) -> None:
        """Take the run's announcement ahead of the messages (an export, which has the whole
        recording): its states are then drawn from the first one on."""
        self._on_run_info(info)

    def know(self, spec) -> None:
        """Take the run's kind (a :class:`~tubempc.loop.spec.RunSpec`) ahead of its RunInfo:
        a live viewer told the run on its command line draws, and advertises
        (:meth:`channels`), the run's own channels before the first message."""
        self.spec = spec
        self._take(spec.describe(), spec)

    def channels(self, agents) -> list[tuple[str, str, bytes | None]]:
        """``(topic, schema, JSON Schema or None)`` of every channel this converter writes for
        a run of ``agents``, as far as it knows the run (its kind from :meth:`know` or a
        RunInfo): a live viewer advertises them at start, so that a client can subscribe
        before the first step."""
        out: list[tuple[str, str, bytes | None]] = [(LOG_TOPIC, LOG, None),
                                                    (keys.RUN_INFO, m.RunInfo.SCHEMA, None)]
        if self.has_scene:
            out += [(TF_TOPIC, FRAME_TRANSFORMS, None), (PATH_TOPIC, SCENE_UPDATE, None)]
        spec = self.spec
        for a in agents:
            if self.plots is not None:
                out += [(t, s, self.plots.schema_bytes(s))
                        for t, s in self.plots.topics(a).items()]  # fmt: skip
            elif self.has_scene:
                out += [(t, s, None) for t, s in robot_topics(a).items()]
            wire = (
                (keys.state(a), spec.state_type if spec is not None else None),
                (keys.cmd(a), spec.command_type if spec is not None else None),
                (keys.diag(a), None),
            )
            for key, typ in wire:
                typ = typ or keys.message_type_for_key(key)
                out.append((key, typ.SCHEMA, None))
        return out

    def _on_run_info(self, msg: m.RunInfo) -> None:
        for r in msg.robots:
            if r not in self.robots:
                self.robots.append(r)
        self._take(dict(msg.scenario), None)

    def _take(self, description: dict, spec) -> None:
        """What a run's description says: its kind's own plots, or the robot's geometry."""
        if self.plots is None and self.scenario is None:
            # the run's kind, for its own plots (imported here: the kinds import the design's
            # solvers, which a converter of the robot's scene alone does not need)

            try:
                spec = spec if spec is not None else kinds.from_description(description)
                self.plots = spec.foxglove_plots()
            except (MessageError, ScenarioError, ValueError, TypeError, KeyError):
                self.plots = None
            if self.plots is not None:
                return
        try:
            scenario = scenario_from_dict(description)
        except (ScenarioError, ValueError, TypeError):
            return  # not a scenario this version reads: JSON channels only
        if self.scenario is None or scenario.to_dict() != self.scenario.to_dict():
            self.set_scenario(scenario)

    def _log(self, ev: m.Event, log_ns: int) -> FoxgloveOut:
        text = f"{ev.kind}: {ev.text}" if ev.text else ev.kind
        msg = fm.Log(timestamp=_time(log_ns), level=_LOG_LEVELS.get(ev.kind, fm.LogLevel.Info),
                     message=text, name=ev.service)  # fmt: skip
        return FoxgloveOut(LOG_TOPIC, LOG, msg, log_ns)

    def path_update(self, log_ns: int) -> FoxgloveOut:
        """The reference path as a SceneUpdate (entity ``reference_path`` in ``world``)."""
        self._path_sent_ns = log_ns
        ref = self._ref_pose if self._ref_pose is not None else np.zeros((0, 3))
        line = fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineStrip,
            thickness=0.04,
            points=[fm.Point3(x=float(x), y=float(y), z=0.0) for x, y in ref[:, :2]],
            color=_color(0.35, 0.35, 0.4, 0.9),
        )
        start = fm.SpherePrimitive(pose=_pose(*ref[0]) if len(ref) else _pose(0, 0, 0),
                                   size=fm.Vector3(x=0.15, y=0.15, z=0.15),
                                   color=_color(0.2, 0.7, 0.2))  # fmt: skip
        ent = fm.SceneEntity(timestamp=_time(log_ns), frame_id=WORLD, id="reference_path",
                             lines=[line], spheres=[start] if len(ref) else [])  # fmt: skip
        return FoxgloveOut(PATH_TOPIC, SCENE_UPDATE, fm.SceneUpdate(entities=[ent]), log_ns)

    def _on_state(self, st: m.State, log_ns: int) -> list[FoxgloveOut]:
        r = st.robot
        if r not in self.robots:
            self.robots.append(r)
        self._states[r] = st
        x, y, th = (float(v) for v in st.pose)
        ts = _time(log_ns)
        tfs = [fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=r,
                                 translation=fm.Vector3(x=x, y=y, z=0.0),
                                 rotation=_quat_z(th))]  # fmt: skip
        ref = self._ref_at(st.k)
        if ref is not None:
            tfs.append(fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD,
                                         child_frame_id=f"{r}/reference",
                                         translation=fm.Vector3(x=float(ref[0]), y=float(ref[1]),
                                                                z=0.0),
                                         rotation=_quat_z(float(ref[2]))))  # fmt: skip
        trail = self._trails.setdefault(r, deque(maxlen=max(self.trail, 1)))
        trail.append(_pose(x, y, th))
        out = [
            FoxgloveOut(TF_TOPIC, FRAME_TRANSFORMS, fm.FrameTransforms(transforms=tfs), log_ns),
            FoxgloveOut(poses_topic(r), POSES_IN_FRAME,
                        fm.PosesInFrame(timestamp=ts, frame_id=WORLD, poses=list(trail)), log_ns),
            FoxgloveOut(scene_topic(r), SCENE_UPDATE,
                        fm.SceneUpdate(entities=[self._body(r, st, ts)]), log_ns),
        ]  # fmt: skip
        if self._ref_pose is not None:
            N = self.scenario.horizon
            idx = np.minimum(np.arange(st.k, st.k + N + 1), len(self._ref_pose) - 1)
            poses = [_pose(*p) for p in self._ref_pose[idx]]
            out.append(FoxgloveOut(reference_topic(r), POSES_IN_FRAME,
                                   fm.PosesInFrame(timestamp=ts, frame_id=WORLD, poses=poses),
                                   log_ns))  # fmt: skip
        return out

    def _body(self, robot: str, st: m.State, ts: fm.Timestamp) -> fm.SceneEntity:
        """The robot in its own frame: two tracks, a hull, a heading arrow, its name."""
        b = float(self.scenario.robot.b) if self.scenario is not None else 0.5
        rgb = (0.85, 0.1, 0.1) if st.status == "safe_stop" else _robot_color(robot)
        length, track_w = 0.7, 0.12
        cubes = [
            fm.CubePrimitive(pose=_pose(0.0, side * b / 2.0, 0.0, 0.09),
                             size=fm.Vector3(x=length, y=track_w, z=0.18),
                             color=_color(0.15, 0.15, 0.15))
            for side in (1.0, -1.0)
        ]  # fmt: skip
        cubes.append(fm.CubePrimitive(pose=_pose(0.0, 0.0, 0.0, 0.2),
                                      size=fm.Vector3(x=length * 0.8, y=b - track_w, z=0.16),
                                      color=_color(*rgb)))  # fmt: skip
        arrow = fm.ArrowPrimitive(pose=_pose(0.0, 0.0, 0.0, 0.32), shaft_length=0.45,
                                  shaft_diameter=0.04, head_length=0.15, head_diameter=0.1,
                                  color=_color(1.0, 1.0, 1.0))  # fmt: skip
        text = fm.TextPrimitive(pose=_pose(0.0, 0.0, 0.0, 0.6), billboard=True, font_size=14.0,
                                scale_invariant=True, color=_color(1.0, 1.0, 1.0),
                                text=f"{robot} k={st.k}")  # fmt: skip
        return fm.SceneEntity(timestamp=ts, frame_id=robot, id="body", frame_locked=True,
                              cubes=cubes, arrows=[arrow], texts=[text])  # fmt: skip

    def _bounds(self, d: m.Diagnostics) -> dict:
        out: dict[str, Any] = {"robot": d.robot, "k": int(d.k)}
        if self.scenario is not None:
            E = np.asarray(self.scenario.E_half, float)
            out["e_max"], out["e_min"] = E.tolist(), (-E).tolist()
            v = float(self.scenario.robot.v_track_max)
            out["v_max"], out["v_min"] = v, -v
        if d.tightened_x_b.size == 6:
            out["tightened_max"] = d.tightened_x_b[:3].tolist()
            out["tightened_min"] = (-d.tightened_x_b[3:]).tolist()
        if d.tube_support.size == 6:
            out["tube"] = np.maximum(d.tube_support[:3], d.tube_support[3:]).tolist()
        return out

    def _on_diag(self, d: m.Diagnostics, log_ns: int) -> list[FoxgloveOut]:
        out = [FoxgloveOut(bounds_topic(d.robot), BOUNDS_SCHEMA, _json_bytes(self._bounds(d)),
                           log_ns)]  # fmt: skip
        ref = self._ref_at(d.k)
        if ref is None or d.tightened_x_b.size != 6:
            return out  # not the robot's 3-D error system: nothing to draw
        st = self._states.get(d.robot)
        theta = float(st.pose[2]) if st is not None and st.k == d.k else float(ref[2])
        ts = _time(log_ns)
        lines = []
        E = np.asarray(self.scenario.E_half, float)
        lines.append(_loop(error_to_world(error_box(-E, E), ref, theta),
                           _color(0.6, 0.6, 0.6, 0.6), 0.015, 0.01))  # fmt: skip
        hi, lo = d.tightened_x_b[:3], -d.tightened_x_b[3:]
        if np.all(lo[:2] <= hi[:2]):
            lines.append(_loop(error_to_world(error_box(lo, hi), ref, theta),
                               _color(1.0, 0.55, 0.0, 0.95), 0.025, 0.02))  # fmt: skip
        spheres = []
        z = d.nominal_state
        p_nom = error_to_world(np.asarray(z[:2], float)[None, :], ref, theta)[0]
        spheres.append(fm.SpherePrimitive(pose=_pose(p_nom[0], p_nom[1], theta, 0.05),
                                          size=fm.Vector3(x=0.08, y=0.08, z=0.08),
                                          color=_color(0.0, 0.75, 0.85)))  # fmt: skip
        if d.tube_support.size == 6:
            h = d.tube_support
            corners = error_box(np.asarray(z[:2]) - h[3:5], np.asarray(z[:2]) + h[:2])
            lines.append(_loop(error_to_world(corners, ref, theta),
                               _color(0.0, 0.75, 0.85, 0.95), 0.01, 0.03))  # fmt: skip
        ent = fm.SceneEntity(timestamp=ts, frame_id=WORLD, id="tube", lines=lines,
                             spheres=spheres)  # fmt: skip
        entities = [ent]
        plan = self._prediction(d, ts)
        if plan is not None:
            entities.append(plan)
        out.append(FoxgloveOut(scene_topic(d.robot), SCENE_UPDATE,
                               fm.SceneUpdate(entities=entities), log_ns))  # fmt: skip
        return out

    def _prediction(self, d: m.Diagnostics, ts) -> fm.SceneEntity | None:
        """The QP's nominal prediction ``x~_0..x~_N`` as a line in the world (entity
        ``nominal_prediction``): each predicted error ``e_i`` put back around the reference
        pose of step ``k + i`` with the heading it implies, ``θ_ref - e_θ``."""
        z = np.asarray(d.nominal_plan, float)
        if z.size < 6 or z.size % 3:
            return None
        z = z.reshape(-1, 3)
        pts = []
        for i, e in enumerate(z):
            ref = self._ref_at(d.k + i)
            if ref is None:
                return None
            pts.append(error_to_world(e[None, :2], ref, float(ref[2] - e[2]))[0])
        line = fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineStrip,
            thickness=0.02,
            scale_invariant=False,
            points=[fm.Point3(x=float(x), y=float(y), z=0.04) for x, y in pts],
            color=_color(0.0, 0.75, 0.85, 0.9),
        )
        return fm.SceneEntity(timestamp=ts, frame_id=WORLD, id="nominal_prediction",
                              lines=[line])  # fmt: skip


_TYPED_CHANNELS = {
    SCENE_UPDATE: fch.SceneUpdateChannel,
    FRAME_TRANSFORMS: fch.FrameTransformsChannel,
    POSES_IN_FRAME: fch.PosesInFrameChannel,
    LOG: fch.LogChannel,
}


class FoxgloveSink:
    """Logs :class:`FoxgloveOut` messages on the channels of one ``foxglove.Context``: a typed
    channel of the SDK per well-known topic, a generic JSON channel (``jsonschema`` schema) per
    JSON topic, each created on first use (or ahead with :meth:`declare`)."""

    def __init__(self, context: foxglove.Context):
        self.context = context
        self.channels: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def declare(self, topic: str, schema: str, json_schema: bytes | None = None) -> None:
        """Create the channel of ``topic`` now (a WebSocket server advertises it at once)."""
        if topic in self.channels:
            return
        if schema in _TYPED_CHANNELS:
            ch = _TYPED_CHANNELS[schema](topic, context=self.context)
        else:
            ch = foxglove.Channel(
                topic,
                schema=foxglove.Schema(name=schema, encoding="jsonschema",
                                       data=json_schema or json_schema_bytes(schema)),
                message_encoding=JSON,
                context=self.context,
            )  # fmt: skip
        self.channels[topic] = ch
        self.counts.setdefault(topic, 0)

    def log(self, out: FoxgloveOut) -> None:
        self.declare(out.topic, out.schema, out.json_schema)
        self.channels[out.topic].log(out.message, log_time=int(out.log_time_ns))
        self.counts[out.topic] += 1

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()
        self.channels.clear()
