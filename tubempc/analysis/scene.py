"""Recorded messages → Foxglove messages: one conversion for the export and the live viewer.

:class:`SceneConverter` turns each tubempc message (the bytes of a recording or of a Zenoh
sample, with its log time) into the messages Foxglove shows. What every run has:

============================  ============================  =====================================
topic                         schema                        what
============================  ============================  =====================================
(each recorded key)           (its tubempc schema)          the message itself as JSON
                                                            (``jsonschema`` schemas)
``/foxglove/log``             ``foxglove.Log``              every Event
============================  ============================  =====================================

and what the run's kind draws of its own: the plots of its spec
(:meth:`RunSpec.foxglove_plots <tubempc.loop.spec.RunSpec.foxglove_plots>`, an object of the
:class:`FoxglovePlots` protocol), once the run is known (its ``RunInfo``, or a spec given
ahead). The robot's are its 3-D scene (:mod:`tubempc.kinds.robot.foxglove`: ``/tf``, the
reference path, each robot's body, tube and poses, in Foxglove's well-known schemas, the typed
messages of the ``foxglove-sdk`` package, which encodes them as protobuf); a system's are
plots that know its states by name (:mod:`tubempc.kinds.system.foxglove`). A recording that
does not say what it ran gets what the fallback kind draws without its description
(:meth:`RunSpec.unannounced_plots <tubempc.loop.spec.RunSpec.unannounced_plots>`: the robot's
bounds of each Diagnostics).

:class:`FoxgloveSink` logs what the converter returns on the channels of one
``foxglove.Context`` (an MCAP writer's or a WebSocket server's). Nothing here imports Zenoh,
and nothing here knows a kind.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Protocol

import foxglove
from foxglove import channels as fch
from foxglove import messages as fm

from .. import kinds
from .._moved import moved_names
from ..errors import MessageError, ScenarioError
from ..wire import keys
from ..wire import messages as m
from ..wire.recording import INVALID_SCHEMA, INVALID_TOPIC
from .jsonview import INVALID_JSON_SCHEMA, to_json_object

__all__ = [
    "LOG_TOPIC",
    "SCENE_UPDATE",
    "FRAME_TRANSFORMS",
    "POSES_IN_FRAME",
    "LOG",
    "WELL_KNOWN",
    "Channel",
    "FoxgloveOut",
    "FoxglovePlots",
    "SceneConverter",
    "FoxgloveSink",
    "foxglove_time",
    "json_bytes",
    "json_schema_bytes",
]

LOG_TOPIC = "/foxglove/log"

SCENE_UPDATE = "foxglove.SceneUpdate"
FRAME_TRANSFORMS = "foxglove.FrameTransforms"
POSES_IN_FRAME = "foxglove.PosesInFrame"
LOG = "foxglove.Log"
JSON = "json"

WELL_KNOWN = (FRAME_TRANSFORMS, SCENE_UPDATE, POSES_IN_FRAME, LOG)
"""The Foxglove schemas written as typed messages of the SDK (the others are JSON)."""

Channel = tuple[str, str, "bytes | None"]
"""``(topic, schema, JSON Schema or None)``: a channel a converter writes (None: a
well-known schema, or a tubempc message's, which :func:`json_schema_bytes` knows)."""


def json_schema_bytes(name: str) -> bytes:
    """The JSON Schema (as bytes) of a tubempc message's schema name (or of an invalid
    record's)."""
    if name == INVALID_SCHEMA:
        schema = INVALID_JSON_SCHEMA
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


def json_bytes(obj: dict) -> bytes:
    """A JSON channel's message: compact, NaN refused."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def foxglove_time(ns: int) -> fm.Timestamp:
    """A log time in ns as Foxglove's timestamp."""
    return fm.Timestamp(int(ns) // 1_000_000_000, int(ns) % 1_000_000_000)


class FoxglovePlots(Protocol):
    """What a kind draws in Foxglove of its own (its spec's ``foxglove_plots()``)."""

    @property
    def scene(self) -> bool:
        """True when it draws a 3-D scene (an export says so in its metadata)."""

    def shared_channels(self) -> list[Channel]:
        """The run's channels that are no one agent's (the robot's ``/tf``)."""

    def channels(self, agent: str) -> list[Channel]:
        """The channels of one agent (a live viewer advertises them before the first step)."""

    def convert(self, msg: m.Message, log_ns: int) -> list[FoxgloveOut]:
        """Its Foxglove messages of one decoded message (those on a JSON channel with their
        ``json_schema``)."""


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



def _canonical(description: dict) -> str:
    return json.dumps(description, sort_keys=True, default=str)


class SceneConverter:
    """Turns tubempc messages into Foxglove messages (see the module docstring).

    run : the run, if known before its ``RunInfo`` arrives (a spec, or what a kind is built
        of: a scenario, a system; a RunInfo that describes another run replaces it). json :
        also return each message as JSON on its own topic. (``scenario=``, its name when only
        the robot's was known, works for a release with a warning; the robot's ``trail`` and
        ``path_period_s`` are :class:`tubempc.kinds.robot.foxglove.RobotScene`'s.)

    Stateful (what the kind's plots keep: the robot's last state and trail), not thread-safe:
    one converter per stream of messages, in log-time order.
    """

    def __init__(self, run: Any = None, *, json: bool = True, scenario: Any = None):
        if scenario is not None:
            warnings.warn("SceneConverter(scenario=...) is SceneConverter(run=...)",
                          DeprecationWarning, stacklevel=2)  # fmt: skip
            run = scenario if run is None else run
        self.json = json
        self.spec = None
        """The run's kind (a :class:`~tubempc.loop.spec.RunSpec`), once known."""
        self.plots: FoxglovePlots | None = None
        """The plots of the run's kind (its spec's ``foxglove_plots()``), once known."""
        self._described: str | None = None
        self._unannounced: FoxglovePlots | None = None
        self.last: m.Message | None = None
        """The message the last :meth:`convert` decoded (None for an ``/_invalid`` record)."""
        if run is not None:
            self.know(kinds.as_spec(run))

    @property
    def has_scene(self) -> bool:
        """True when the run's kind draws a 3-D scene of it (the robot's, with its scenario)."""
        return self.plots is not None and bool(self.plots.scene)

    def _drawing(self) -> FoxglovePlots | None:
        """The run's plots, else what the fallback kind draws of a run it was not told."""
        if self.plots is not None:
            return self.plots
        if self._unannounced is None:
            self._unannounced = kinds.fallback().unannounced_plots()
        return self._unannounced

    # ------------------------------------------------------------------ conversion
    def convert(self, topic: str, data: bytes, log_time_ns: int) -> list[FoxgloveOut]:
        """The Foxglove messages of one recorded message. Raises
        :class:`~tubempc.errors.MessageError` if the payload does not decode."""
        out: list[FoxgloveOut] = []
        self.last = None
        if topic == INVALID_TOPIC:
            name, obj = to_json_object(topic, data)
            if self.json:
                out.append(FoxgloveOut(topic, name, json_bytes(obj), log_time_ns))
            return out
        msg = self.last = m.decode(data)
        if self.json:
            out.append(FoxgloveOut(topic, msg.SCHEMA, json_bytes(msg.to_dict()), log_time_ns))
        if isinstance(msg, m.RunInfo):
            self._take(dict(msg.scenario), None)
        elif isinstance(msg, m.Event):
            out.append(self._log(msg, log_time_ns))
        plots = self._drawing()
        if plots is not None:
            out += plots.convert(msg, log_time_ns)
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
        self._take(dict(info.scenario), None)

    def know(self, spec) -> None:
        """Take the run's kind (a :class:`~tubempc.loop.spec.RunSpec`) ahead of its RunInfo:
        a live viewer told the run on its command line draws, and advertises
        (:meth:`channels`), the run's own channels before the first message."""
        self._take(spec.describe(), spec)

    def channels(self, agents) -> list[Channel]:
        """Every channel this converter writes for a run of ``agents``, as far as it knows
        the run (its kind from :meth:`know` or a RunInfo): a live viewer advertises them at
        start, so that a client can subscribe before the first step."""
        out: list[Channel] = [(LOG_TOPIC, LOG, None), (keys.RUN_INFO, m.RunInfo.SCHEMA, None)]
        if self.plots is not None:
            out += self.plots.shared_channels()
        spec = self.spec
        for a in agents:
            if self.plots is not None:
                out += self.plots.channels(a)
            wire = (
                (keys.state(a), spec.state_type if spec is not None else None),
                (keys.cmd(a), spec.command_type if spec is not None else None),
                (keys.diag(a), None),
            )
            for key, typ in wire:
                typ = typ or keys.message_type_for_key(key)
                out.append((key, typ.SCHEMA, None))
        return out

    def _take(self, description: dict, spec) -> None:
        """A run's description: its kind and that kind's plots (a description this version
        reads not: the JSON channels only, as before it)."""
        canonical = _canonical(description)
        if canonical == self._described:
            return
        try:
            spec = spec if spec is not None else kinds.from_description(description)
            plots = spec.foxglove_plots()
        except (MessageError, ScenarioError, ValueError, TypeError, KeyError):
            return
        self.spec, self.plots, self._described = spec, plots, canonical

    def _log(self, ev: m.Event, log_ns: int) -> FoxgloveOut:
        text = f"{ev.kind}: {ev.text}" if ev.text else ev.kind
        msg = fm.Log(timestamp=foxglove_time(log_ns),
                     level=_LOG_LEVELS.get(ev.kind, fm.LogLevel.Info),
                     message=text, name=ev.service)  # fmt: skip
        return FoxgloveOut(LOG_TOPIC, LOG, msg, log_ns)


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


# the robot's channels, here before its kind's package had them
__getattr__ = moved_names(__name__, dict.fromkeys(
    ("WORLD", "TF_TOPIC", "PATH_TOPIC", "BOUNDS_SCHEMA", "BOUNDS_JSON_SCHEMA", "scene_topic",
     "poses_topic", "reference_topic", "bounds_topic", "robot_topics"),
    "tubempc.kinds.robot.foxglove"))  # fmt: skip
