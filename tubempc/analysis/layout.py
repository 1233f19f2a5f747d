"""The pieces of a Foxglove layout (the format the Foxglove app imports: Layouts → Import from
file, ``configById`` + a mosaic tree), from which each kind builds its own
(:meth:`RunSpec.foxglove_layout <tubempc.loop.spec.RunSpec.foxglove_layout>`: the robot's in
:mod:`tubempc.kinds.robot.foxglove`, a system's in :mod:`tubempc.kinds.system.foxglove`), and
the two questions the tests ask of one: which panels its mosaic places, which message paths its
plots read.
"""

from __future__ import annotations

from .._moved import moved_names

__all__ = ["COLORS", "series", "plot", "column", "placed_panels", "plot_paths"]

COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")
"""The colours of a plot's series, in turn."""


def series(value: str, label: str, i: int, colors=COLORS) -> dict:
    """The ``i``-th series of a plot: ``value`` a message path; all but the first thin."""
    s = {"value": value, "enabled": True, "timestampMethod": "receiveTime", "label": label,
         "color": colors[i % len(colors)]}  # fmt: skip
    if i:
        s["lineSize"] = 1
    return s


def plot(title: str, paths: list[tuple[str, str]], unit: str, colors=COLORS) -> dict:
    """A plot panel of ``(message path, label)`` series against time."""
    return {
        "title": title,
        "paths": [series(v, lab, i, colors) for i, (v, lab) in enumerate(paths)],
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


def column(ids: list[str]) -> dict | str:
    """A mosaic column of equal panels (a balanced tree of splits)."""
    if len(ids) == 1:
        return ids[0]
    half = len(ids) // 2
    return {"direction": "column", "first": column(ids[:half]), "second": column(ids[half:]),
            "splitPercentage": 100.0 * half / len(ids)}  # fmt: skip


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


# the robot's layout, here before its kind's package had it
__getattr__ = moved_names(__name__, dict.fromkeys(("foxglove_layout", "write_layout", "SHIPPED"),
                                                  "tubempc.kinds.robot.foxglove"))  # fmt: skip
