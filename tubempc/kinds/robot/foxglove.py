"""The robot's Foxglove channels: its 3-D scene, the bounds beside its plots, its layout.

:class:`RobotScene` is what :meth:`RobotSpec.foxglove_plots
<tubempc.kinds.robot.RobotSpec.foxglove_plots>` gives the one conversion of the export and
the live viewer (:class:`tubempc.analysis.scene.SceneConverter`): it turns the robot's
messages into Foxglove's well-known schemas (the typed messages of the ``foxglove-sdk``
package, which encodes them as protobuf) and one JSON channel of bounds:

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
============================  ============================  =====================================

A set in error coordinates becomes positions in the world: the error is in the robot frame,
``e_xy = R(θ)ᵀ (p_ref - p)``, so the robot positions whose error lies in a set ``S`` are
``p_ref - R(θ) S`` (θ the measured heading of that step, the reference heading if the state was
not seen). The geometry needs the scenario (the reference, ``E``, ``v_max``, the track width).
Without it (``RobotScene(None)``: a recording that does not say what it ran, drawn as the
fallback kind draws it) only the bounds the Diagnostics carry are written. The recording holds
the nominal state ``z_k`` of each step, not the nominal prediction over the horizon, so the
scene shows the nominal position only.

:func:`foxglove_layout` is a Foxglove layout of those channels for one robot (shipped as
``deploy/foxglove/tubempc-layout.json``): a 3D panel following the robot (the reference path,
the robot's body, its tube and the tightened set ``Ẽ_N``, its measured and reference poses),
plots of the tracking errors against the bounds of ``E`` and of ``Ẽ_N``, of the track commands
against ``±v_max``, of the tube size, and the event log. It references only the channels and
message paths that :class:`RobotScene` writes (tested). Nothing here imports Zenoh.
"""

from __future__ import annotations

import json
import math
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from foxglove import messages as fm

from ...analysis.layout import column, plot
from ...analysis.scene import (
    FRAME_TRANSFORMS,
    LOG_TOPIC,
    POSES_IN_FRAME,
    SCENE_UPDATE,
    FoxgloveOut,
    foxglove_time,
    json_bytes,
)
from ...robot.error import error_box, error_to_world
from ...scenario import Scenario, build_reference
from ...wire import messages as m

__all__ = [
    "RobotScene",
    "WORLD",
    "TF_TOPIC",
    "PATH_TOPIC",
    "BOUNDS_SCHEMA",
    "BOUNDS_JSON_SCHEMA",
    "scene_topic",
    "poses_topic",
    "reference_topic",
    "bounds_topic",
    "robot_topics",
    "foxglove_layout",
    "write_layout",
    "SHIPPED",
]

WORLD = "world"
"""The frame the scene is drawn in."""
TF_TOPIC = "/tf"
PATH_TOPIC = "/foxglove/path"
BOUNDS_SCHEMA = "tubempc.foxglove.Bounds"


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


BOUNDS_SCHEMA_BYTES = json.dumps(BOUNDS_JSON_SCHEMA, sort_keys=True).encode()


_PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.40, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76)]  # fmt: skip


def _robot_color(robot: str) -> tuple[float, float, float]:
    digits = "".join(c for c in robot if c.isdigit())
    i = int(digits[-6:]) if digits else sum(map(ord, robot))
    return _PALETTE[i % len(_PALETTE)]


def _quat_z(theta: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def _pose(x: float, y: float, theta: float, z: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(z)),
                   orientation=_quat_z(float(theta)))  # fmt: skip


def _color(r: float, g: float, b: float, a: float = 1.0) -> fm.Color:
    return fm.Color(r=r, g=g, b=b, a=a)


def _loop(points: np.ndarray, color: fm.Color, thickness: float, z: float) -> fm.LinePrimitive:
    return fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineLoop,
        thickness=thickness,
        scale_invariant=False,
        points=[fm.Point3(x=float(x), y=float(y), z=z) for x, y in points],
        color=color,
    )



class RobotScene:
    """The robot's Foxglove channels (see the module docstring): the plots of a
    :class:`~tubempc.kinds.robot.RobotSpec`, in the protocol of
    :class:`tubempc.analysis.scene.FoxglovePlots`.

    scenario : the run's scenario (the geometry), or None: the bounds of the Diagnostics only.
    trail : measured poses kept per robot for ``/foxglove/<robot>/poses``. path_period_s : the
    reference path is sent again when this much log time has passed (a viewer that joins
    late, or seeks in a file, still gets it).

    Stateful (the last state of each robot, the trail), not thread-safe: one per stream of
    messages, in log-time order.
    """

    def __init__(self, scenario: Scenario | None = None, *, trail: int = 200,
                 path_period_s: float = 1.0):  # fmt: skip
        self.scenario = scenario
        self.trail = int(trail)
        self.path_period_ns = int(path_period_s * 1e9)
        self._ref_pose: np.ndarray | None = (
            np.asarray(build_reference(scenario).pose, float) if scenario is not None else None)
        self._path_sent_ns: int | None = None
        self._states: dict[str, m.State] = {}
        self._trails: dict[str, deque] = {}

    @property
    def scene(self) -> bool:
        """True when the geometry is known (the 3-D channels are written)."""
        return self.scenario is not None

    def shared_channels(self) -> list[tuple[str, str, bytes | None]]:
        """The run's channels that are no one robot's: ``/tf`` and the reference path."""
        if not self.scene:
            return []
        return [(TF_TOPIC, FRAME_TRANSFORMS, None), (PATH_TOPIC, SCENE_UPDATE, None)]

    def channels(self, agent: str) -> list[tuple[str, str, bytes | None]]:
        """One robot's channels, ``(topic, schema, JSON Schema or None)``."""
        if not self.scene:
            return []
        return [(t, s, BOUNDS_SCHEMA_BYTES if s == BOUNDS_SCHEMA else None)
                for t, s in robot_topics(agent).items()]  # fmt: skip

    def convert(self, msg: m.Message, log_ns: int) -> list[FoxgloveOut]:
        """The Foxglove messages of one decoded message (and the reference path, when it is
        due)."""
        if not self.scene:
            return [self._bounds_out(msg, log_ns)] if isinstance(msg, m.Diagnostics) else []
        out: list[FoxgloveOut] = []
        if isinstance(msg, m.State):
            out += self._on_state(msg, log_ns)
        elif isinstance(msg, m.Diagnostics):
            out += self._on_diag(msg, log_ns)
        last = self._path_sent_ns
        if last is None or log_ns - last >= self.path_period_ns:
            out.append(self.path_update(log_ns))
        return out

    def _ref_at(self, k: int) -> np.ndarray | None:
        if self._ref_pose is None or len(self._ref_pose) == 0:
            return None
        return self._ref_pose[min(max(int(k), 0), len(self._ref_pose) - 1)]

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
        ent = fm.SceneEntity(timestamp=foxglove_time(log_ns), frame_id=WORLD,
                             id="reference_path",
                             lines=[line], spheres=[start] if len(ref) else [])  # fmt: skip
        return FoxgloveOut(PATH_TOPIC, SCENE_UPDATE, fm.SceneUpdate(entities=[ent]), log_ns)

    def _on_state(self, st: m.State, log_ns: int) -> list[FoxgloveOut]:
        r = st.robot
        self._states[r] = st
        x, y, th = (float(v) for v in st.pose)
        ts = foxglove_time(log_ns)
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

    def _bounds_out(self, d: m.Diagnostics, log_ns: int) -> FoxgloveOut:
        return FoxgloveOut(bounds_topic(d.robot), BOUNDS_SCHEMA, json_bytes(self._bounds(d)),
                           log_ns, BOUNDS_SCHEMA_BYTES)  # fmt: skip

    def _on_diag(self, d: m.Diagnostics, log_ns: int) -> list[FoxgloveOut]:
        out = [self._bounds_out(d, log_ns)]
        ref = self._ref_at(d.k)
        if ref is None or d.tightened_x_b.size != 6:
            return out  # not the robot's 3-D error system: nothing to draw
        st = self._states.get(d.robot)
        theta = float(st.pose[2]) if st is not None and st.k == d.k else float(ref[2])
        ts = foxglove_time(log_ns)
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



SHIPPED = Path("deploy") / "foxglove" / "tubempc-layout.json"
"""Where the project ships the layout of robot ``r0`` (relative to the repository root)."""


def foxglove_layout(robot: str = "r0") -> dict:
    """The layout of a run, centred on ``robot`` (a JSON-able dict)."""
    cmd, diag_b = f"tubempc/{robot}/cmd", bounds_topic(robot)
    error_axes = (("e_x", 0, "m"), ("e_y", 1, "m"), ("e_theta", 2, "rad"))
    panels: dict[str, dict] = {
        "3D!tubempc": {
            "cameraState": {"distance": 9.0, "perspective": True, "phi": 50.0,
                            "thetaOffset": 0.0, "targetOffset": [0, 0, 0], "target": [0, 0, 0],
                            "targetOrientation": [0, 0, 0, 1], "fovy": 45, "near": 0.05,
                            "far": 5000},
            "followMode": "follow-position",
            "followTf": robot,
            "scene": {"enableStats": False, "transforms": {"showLabel": True, "axisScale": 0.4}},
            "transforms": {},
            "topics": {
                TF_TOPIC: {"visible": True},
                PATH_TOPIC: {"visible": True},
                scene_topic(robot): {"visible": True},
                poses_topic(robot): {"visible": True, "type": "line", "lineWidth": 0.03,
                                     "gradient": ["#1f77b4ff", "#1f77b4ff"]},
                reference_topic(robot): {"visible": True, "type": "arrow",
                                         "arrowScale": [0.3, 0.06, 0.06],
                                         "gradient": ["#2ca02cff", "#2ca02cff"]},
            },
            "layers": {
                "grid": {"visible": True, "layerId": "foxglove.Grid", "frameId": "world",
                         "size": 20, "divisions": 20, "lineWidth": 1, "color": "#248eff40",
                         "position": [0, 0, 0], "rotation": [0, 0, 0], "order": 1},
            },
            "publish": {"type": "point", "poseTopic": "/move_base_simple/goal",
                        "pointTopic": "/clicked_point", "poseEstimateTopic": "/initialpose",
                        "poseEstimateXDeviation": 0.5, "poseEstimateYDeviation": 0.5,
                        "poseEstimateThetaDeviation": 0.26179939},
            "imageMode": {},
        },
    }  # fmt: skip
    for name, i, unit in error_axes:
        panels[f"Plot!{name}"] = plot(
            f"{robot}: tracking error {name} against E and the tightened set",
            [
                (f"{cmd}.e[{i}]", name),
                (f"{diag_b}.e_max[{i}]", "E max"),
                (f"{diag_b}.e_min[{i}]", "E min"),
                (f"{diag_b}.tightened_max[{i}]", "E ⊖ R_N max"),
                (f"{diag_b}.tightened_min[{i}]", "E ⊖ R_N min"),
            ],
            unit,
        )
    panels["Plot!tracks"] = plot(
        f"{robot}: track commands against ±v_max",
        [
            (f"{cmd}.V[0]", "V_R requested"),
            (f"{cmd}.V[1]", "V_L requested"),
            (f"{diag_b}.v_max", "+v_max"),
            (f"{diag_b}.v_min", "-v_max"),
        ],
        "m/s",
    )
    panels["Plot!tube"] = plot(
        f"{robot}: tube size (half-size of R_N per axis)",
        [(f"{diag_b}.tube[0]", "e_x [m]"), (f"{diag_b}.tube[1]", "e_y [m]"),
         (f"{diag_b}.tube[2]", "e_theta [rad]")],  # fmt: skip
        "m, rad",
    )
    panels["RosOut!events"] = {"searchTerms": [], "minLogLevel": 1, "topicToRender": LOG_TOPIC}
    plots = [k for k in panels if k.startswith("Plot!")]
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "direction": "row",
            "first": {"direction": "column", "first": "3D!tubempc", "second": "RosOut!events",
                      "splitPercentage": 75},
            "second": column(plots),
            "splitPercentage": 55,
        },
    }  # fmt: skip


def write_layout(path: str | Path, robot: str = "r0") -> Path:
    """Write :func:`foxglove_layout` as JSON (the shipped file is ``write_layout(SHIPPED)``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(foxglove_layout(robot), indent=2, ensure_ascii=False) + "\n")
    return path
