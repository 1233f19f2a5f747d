"""The Foxglove layout of a tubempc run (shipped as ``deploy/foxglove/tubempc-layout.json``).

:func:`foxglove_layout` builds it for one robot: a 3D panel following the robot (the reference
path, the robot's body, its tube and the tightened set ``Ẽ_N``, its measured and reference
poses), plots of the tracking errors against the bounds of ``E`` and of ``Ẽ_N``, of the track
commands against ``±v_max``, of the tube size, and the event log. It references only the
channels and message paths that :mod:`tubempc.analysis.scene` writes (tested), in the layout
format the Foxglove app imports (Layouts → Import from file): ``configById`` + a mosaic tree.
"""

from __future__ import annotations

import json
from pathlib import Path

from .scene import LOG_TOPIC, PATH_TOPIC, TF_TOPIC, bounds_topic, poses_topic, reference_topic
from .scene import scene_topic as _scene_topic

__all__ = ["foxglove_layout", "plot_paths", "placed_panels", "SHIPPED", "write_layout"]

SHIPPED = Path("deploy") / "foxglove" / "tubempc-layout.json"
"""Where the project ships the layout of robot ``r0`` (relative to the repository root)."""

_COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]


def _series(value: str, label: str, i: int, *, dashed: bool = False) -> dict:
    s = {"value": value, "enabled": True, "timestampMethod": "receiveTime", "label": label,
         "color": _COLORS[i % len(_COLORS)]}  # fmt: skip
    if dashed:
        s["lineSize"] = 1
    return s


def _plot(title: str, series: list[tuple[str, str]], unit: str) -> dict:
    return {
        "title": title,
        "paths": [_series(v, lab, i, dashed=i > 0) for i, (v, lab) in enumerate(series)],
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": True,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "yAxisLabel": unit,
        "sidebarDimension": 240,
    }


def _column(ids: list[str]) -> dict | str:
    """A mosaic column of equal panels (a balanced tree of splits)."""
    if len(ids) == 1:
        return ids[0]
    half = len(ids) // 2
    return {"direction": "column", "first": _column(ids[:half]), "second": _column(ids[half:]),
            "splitPercentage": 100.0 * half / len(ids)}  # fmt: skip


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
                _scene_topic(robot): {"visible": True},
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
        panels[f"Plot!{name}"] = _plot(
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
    panels["Plot!tracks"] = _plot(
        f"{robot}: track commands against ±v_max",
        [
            (f"{cmd}.V[0]", "V_R requested"),
            (f"{cmd}.V[1]", "V_L requested"),
            (f"{diag_b}.v_max", "+v_max"),
            (f"{diag_b}.v_min", "-v_max"),
        ],
        "m/s",
    )
    panels["Plot!tube"] = _plot(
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
            "second": _column(plots),
            "splitPercentage": 55,
        },
    }  # fmt: skip


def placed_panels(layout: dict) -> set[str]:
    """The panels the layout's mosaic places (each should be configured, and every
    configured one placed)."""
    placed: set[str] = set()

    def walk(node) -> None:
        if isinstance(node, str):
            placed.add(node)
        else:
            walk(node["first"])
            walk(node["second"])

    walk(layout["layout"])
    return placed


def plot_paths(layout: dict) -> list[str]:
    """Every message path the layout's plots read."""
    return [p["value"] for k, c in layout["configById"].items() if k.startswith("Plot!")
            for p in c["paths"]]  # fmt: skip


def write_layout(path: str | Path, robot: str = "r0") -> Path:
    """Write :func:`foxglove_layout` as JSON (the shipped file is ``write_layout(SHIPPED)``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(foxglove_layout(robot), indent=2, ensure_ascii=False) + "\n")
    return path
