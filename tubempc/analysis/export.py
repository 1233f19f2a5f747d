"""Export a recording for other tools: Foxglove (an MCAP of JSON and well-known schemas) or CSV.

Recordings carry msgpack payloads, which neither Foxglove nor the mcap CLI decode. They do decode
``json`` messages with ``jsonschema`` schemas, so :func:`export_foxglove` rewrites every message as
the JSON of its payload map (:meth:`~tubempc.wire.messages.Message.to_dict`; the same fields,
arrays as lists) under the schema of :func:`tubempc.wire.messages.schema_json`, keeping topics,
log times and metadata records, and adds the 3-D scene in Foxglove's own schemas
(:mod:`tubempc.analysis.scene`, the same conversion as the live ``tubempc foxglove`` service),
written with the ``foxglove-sdk`` MCAP writer. :func:`export_csv` writes one file per channel,
arrays flattened into columns (``pose_0, pose_1, pose_2``).

Both read the source linearly (:func:`~tubempc.wire.recording.read_messages`), so a truncated
recording exports up to its last complete chunk; the returned :class:`ExportResult` carries the
read report.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from pathlib import Path

from .. import __version__
from ..errors import MessageError, RecordingError
from ..ros2.bag import write_bag
from ..wire import keys
from ..wire import messages as m
from ..wire.recording import (
    ReadReport,
    read_messages,
)
from .jsonview import INVALID_JSON_SCHEMA, to_json_object
from .load import check_recording, load, topic_matches

__all__ = [
    "ExportResult",
    "export_foxglove",
    "export_csv",
    "to_json_object",
    "csv_name",
    "INVALID_JSON_SCHEMA",
]

JSON_ENCODING = "json"
JSONSCHEMA = "jsonschema"

@dataclasses.dataclass
class ExportResult:
    """What an export wrote.

    paths : files written. messages : messages exported. skipped : messages left out because
    their payload did not decode (counted, never fatal). channels : topic → messages exported.
    source : the :class:`~tubempc.wire.recording.ReadReport` of the recording read.
    """

    paths: list[Path]
    messages: int
    skipped: int
    channels: dict[str, int]
    source: ReadReport

    def to_dict(self) -> dict:
        return {
            "paths": [str(p) for p in self.paths],
            "messages": self.messages,
            "skipped": self.skipped,
            "channels": dict(self.channels),
            "source_complete": self.source.complete,
            "source_messages": self.source.messages,
            "source_error": self.source.error,
        }


def _same_file(a: Path, b: Path) -> bool:
    try:
        return b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def export_foxglove(
    path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    topics=None,
    compression: str = "zstd",
    scenario=None,
) -> ExportResult:
    """Write ``out``: an MCAP for Foxglove, written with the ``foxglove-sdk`` writer.

    Every recorded message is kept as JSON on its own topic (``jsonschema`` schemas: plots of
    errors, commands, slip and QP figures), and :class:`~tubempc.analysis.scene.SceneConverter`
    adds Foxglove's well-known channels (``/tf``, the reference path, each robot's body, tube
    and poses, the events as ``foxglove.Log``) when the recording's RunInfo (or ``scenario``)
    gives the geometry. Log times, the payloads' own ``seq``/``stamp_ns`` and the metadata
    records are kept; the SDK writes one time per message (publish time = log time) and its
    own sequence per channel. ``topics`` (key-expression patterns,
    :func:`~tubempc.analysis.load.topic_matches`) selects the recorded channels converted.
    The file is written beside ``out`` and renamed when finished, so ``out`` is never partial.
    ``ExportResult.channels`` counts the messages of every channel written.
    """
    # (heavy: foxglove-sdk and the scene's converters, only for an export)
    import foxglove  # (heavy: foxglove-sdk, only for an export)

    # (heavy: foxglove-sdk, only for an export)
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    from .scene import FoxgloveSink, SceneConverter

    src = check_recording(path)
    out = Path(out)
    if _same_file(src, out):
        raise RecordingError(f"refusing to overwrite the source recording {src}")
    comp = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}
    if compression not in comp:
        raise RecordingError(f"compression must be one of {sorted(comp)}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    skipped = 0
    ctx = foxglove.Context()
    sink = FoxgloveSink(ctx)
    conv = SceneConverter(scenario)
    # the run's announcement first, wherever it is in the file (when it is among the topics
    # converted): what it says (the kind, the geometry, a system's names) applies from the
    # first state on
    for topic, _log_ns, _pub_ns, data in read_messages(src):
        if topic == keys.RUN_INFO and topic_matches(topic, topics):
            try:
                info = m.decode(data, m.RunInfo)
            except MessageError:
                continue
            conv.prime(info)
            break
    it = read_messages(src)
    try:
        options = MCAPWriteOptions(compression=comp[compression], profile="")
        writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx,
                                    writer_options=options)  # fmt: skip
        try:
            for topic, log_ns, _pub_ns, data in it:
                if not topic_matches(topic, topics):
                    continue
                try:
                    outs = conv.convert(topic, data, log_ns)
                except MessageError:
                    skipped += 1
                    continue
                for o in outs:
                    sink.log(o)
            for name, meta in it.report.metadata.items():
                writer.write_metadata(name, dict(meta))
            writer.write_metadata(
                "tubempc.export",
                {
                    "format": "foxglove",
                    "writer": f"tubempc/{__version__} export",
                    "source": src.name,
                    "source_complete": str(it.report.complete).lower(),
                    "source_messages": str(it.report.messages),
                    "skipped": str(skipped),
                    "scene": str(conv.has_scene).lower(),
                },
            )
        finally:
            writer.close()
            sink.close()
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    counts = {t: n for t, n in sink.counts.items() if n}
    return ExportResult([out], sum(counts.values()), skipped, counts, it.report)


def csv_name(topic: str) -> str:
    """File name of a channel's CSV: the topic with ``/`` as ``.`` (``tubempc.r0.state.csv``)."""
    safe = "".join(c if c.isalnum() or c in "-_" else "." for c in topic.strip("/"))
    return f"{safe or 'channel'}.csv"


def _cell(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # shortest text that reads back to the same float
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value, separators=(",", ":"))
    return str(value)


def export_csv(path: str | os.PathLike, out_dir: str | os.PathLike, *, topics=None) -> ExportResult:
    """Write one CSV per channel into ``out_dir`` (``tubempc.r0.state.csv``, ...).

    Columns: ``log_time_ns``, ``publish_time_ns``, then the payload's fields in their order;
    a numeric array becomes one column per element (``pose_0, pose_1, pose_2``; a variable-length
    array such as ``tube_support`` as many as its longest value, empty cells where shorter);
    maps and lists of text (``scenario``, ``robots``) are JSON text. Floats are written so they
    read back exactly.
    """
    src = check_recording(path)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise RecordingError(f"{out} exists and is not a directory")
    it = read_messages(src)
    rows: dict[str, list[tuple[int, int, dict]]] = {}
    skipped = 0
    for topic, log_ns, pub_ns, data in it:
        if not topic_matches(topic, topics):
            continue
        try:
            _name, obj = to_json_object(topic, data)
        except MessageError:
            skipped += 1
            continue
        obj.pop("_t", None)
        obj.pop("_v", None)
        rows.setdefault(topic, []).append((log_ns, pub_ns, obj))
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for topic, items in rows.items():
        fields: dict[str, int] = {}  # name → array width (0: one scalar or JSON column)
        for _l, _p, obj in items:
            for k, v in obj.items():
                numeric = isinstance(v, list) and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
                )
                fields[k] = max(fields.get(k, 0), len(v)) if numeric else fields.get(k, 0)
        head = ["log_time_ns", "publish_time_ns"]
        for k, w in fields.items():
            head += [f"{k}_{i}" for i in range(w)] if w else [k]
        p = out / csv_name(topic)
        with open(p, "w", newline="", encoding="utf-8") as f:
            wr = csv.writer(f)
            wr.writerow(head)
            for log_ns, pub_ns, obj in items:
                row = [str(log_ns), str(pub_ns)]
                for k, w in fields.items():
                    v = obj.get(k, "")
                    if w:
                        vals = list(v) if isinstance(v, list) else []
                        row += [_cell(float(x)) for x in vals[:w]] + [""] * (w - len(vals[:w]))
                    else:
                        row.append(_cell(v))
                wr.writerow(row)
        paths.append(p)
    counts = {t: len(v) for t, v in rows.items()}
    return ExportResult(paths, sum(counts.values()), skipped, counts, it.report)


def export_ros2(path: str | os.PathLike, out: str | os.PathLike, *, run=None) -> ExportResult:
    """Write the run as a ROS 2 bag: a rosbag2 directory ``out`` (``metadata.yaml`` and one
    MCAP file of profile ``ros2``, ``ros2msg`` schemas, ``cdr`` messages;
    :mod:`tubempc.ros2.bag`) of the messages the run's kind gives
    (:meth:`~tubempc.loop.spec.RunSpec.ros2_records`: the robot's odometry, twists, ``/tf``,
    reference path and tube markers; a system's state, parameters and input). ``run``: the
    recording already loaded (with its kind assumed, ``--system``/``--scenario``), else
    loaded here; a recording whose kind is not known is refused."""
    src = check_recording(path)
    if run is None:
        run = load(src)
    if run.spec is None:
        raise RecordingError(f"{src}: no run info, so the kind of run is not known (give "
                             "--scenario or --system)")  # fmt: skip
    out = Path(out)
    if _same_file(src, out):
        raise RecordingError(f"refusing to overwrite the source recording {src}")
    channels = write_bag(run.spec.ros2_records(run), out)
    paths = [out / "metadata.yaml", *sorted(out.glob("*.mcap"))]
    return ExportResult(paths=paths, messages=sum(channels.values()), skipped=0,
                        channels=channels, source=run.report)  # fmt: skip
