"""Kinds of run as plug-ins: what differs between the paper's robot, any LTV system and the
next kind, behind one protocol (:class:`~tubempc.loop.spec.RunSpec`), found by name in one
registry.

A kind is a package (or a module) that defines a :class:`~tubempc.loop.spec.RunSpec` subclass
and registers it::

    from tubempc import kinds
    from tubempc.loop.spec import RunSpec

    @kinds.register
    class ToySpec(RunSpec):
        kind = "toy"
        ...

Services, the launcher, replay and the analysis ask the run's spec (its messages, plant,
controllers, design problem, description, metrics, figures, rerun comparison) and never branch
on the kind. The two shipped kinds are :mod:`tubempc.kinds.system` (any LTV system of a file)
and :mod:`tubempc.kinds.robot` (the paper's tracked robot, built on the general machinery).

A kind of one's own is found in every process of a run by naming its module in the
environment variable :data:`PLUGINS_ENV` (``TUBEMPC_KINDS="mypkg.kind,other.kind"``): the
registry imports those modules the first time it is asked, so the design, controller, plant,
recorder and analysis processes all know the kind.
"""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path
from typing import Any

from ..errors import MessageError, TubeMPCError
from ..loop.spec import RunSpec
from ..wire import messages as m

__all__ = [
    "PLUGINS_ENV",
    "load",
    "register",
    "names",
    "named",
    "chosen",
    "chosen_one",
    "fallback",
    "from_options",
    "option_args",
    "from_description",
    "from_run_info",
    "as_spec",
    "read_description",
]

PLUGINS_ENV = "TUBEMPC_KINDS"
"""Environment variable naming the modules of further kinds (comma-separated)."""

_BUILTIN = ("tubempc.kinds.system", "tubempc.kinds.robot")
"""The shipped kinds, imported on first use (so that importing the registry imports no
kind, and a kind may import anything below it)."""

_KINDS: dict[str, type] = {}
_loaded = False


def register(cls: type) -> type:
    """Register a :class:`~tubempc.loop.spec.RunSpec` subclass under its ``kind`` name (a
    class decorator). A second class under the same name replaces the first."""
    if not (isinstance(cls, type) and issubclass(cls, RunSpec)):
        raise TypeError(f"a kind is a RunSpec subclass, got {cls!r}")
    name = getattr(cls, "kind", "")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{cls.__name__}: a kind needs a non-empty 'kind' name")
    m.register(cls.state_type, "state")  # its messages: known to decode and on its keys
    m.register(cls.command_type, "cmd")
    _KINDS[name] = cls
    return cls


def load() -> None:
    """Import the shipped kinds and those named in :data:`PLUGINS_ENV` (once): their specs
    and messages are registered from then on. Every registry question calls it."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    extra = [m.strip() for m in os.environ.get(PLUGINS_ENV, "").split(",") if m.strip()]
    for module in (*_BUILTIN, *extra):
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ImportError(f"kind module {module!r} ({PLUGINS_ENV}): {exc}") from exc


def names() -> tuple[str, ...]:
    """The registered kinds' names, in the order their descriptions are tried."""
    load()
    return tuple(_KINDS)


def named(name: str) -> type:
    """The spec class of kind ``name``."""
    load()
    try:
        return _KINDS[name]
    except KeyError:
        raise KeyError(f"unknown kind {name!r}; registered: {', '.join(_KINDS)}") from None


def _ordered() -> list[type]:
    """The kinds, the most specific first: every kind that recognises its description by a
    key of its own before the robot's, whose scenario maps carry no marker (they are the
    recordings of version 1)."""
    load()
    kinds = list(_KINDS.values())
    return [k for k in kinds if not k.fallback] + [k for k in kinds if k.fallback]


def chosen(opts) -> list[type]:
    """The kinds whose command-line option ``opts`` give (at most one is allowed)."""
    return [k for k in _ordered() if k.chosen_by(opts)]


def fallback() -> type:
    """The kind that runs when the options choose none (the robot's scenario)."""
    found = next((k for k in _ordered() if k.fallback), None)
    if found is None:
        raise TubeMPCError("no kind of run is chosen: give --run FILE")
    return found


def chosen_one(opts) -> type:
    """The one kind the options choose (:func:`chosen`), else :func:`fallback`; two are
    refused, naming their options."""
    found = chosen(opts)
    if len(found) > 1:
        raise TubeMPCError("give either " + " or ".join(k.option for k in found)
                           + ", not both")  # fmt: skip
    return found[0] if found else fallback()


def from_options(opts) -> RunSpec:
    """The run the command-line options ``opts`` say (an argparse namespace or the demo's
    options): ``--run FILE`` (any kind's description), else the kind whose option is given
    (:meth:`~tubempc.loop.spec.RunSpec.chosen_by`), else the fallback kind (the robot's
    scenario); two kinds at once are refused, naming their options."""
    if getattr(opts, "run", None):
        if chosen(opts):
            raise TubeMPCError("give one of --run, " + " or ".join(
                sorted(k.option for k in _ordered() if k.option)))
        return read_description(opts.run)
    return chosen_one(opts).from_options(opts)


def option_args(opts) -> list[str]:
    """The options that say the run of ``opts``, as each service's command line takes them:
    ``--run FILE``, or the chosen kind's own (:meth:`~tubempc.loop.spec.RunSpec.option_args`),
    then ``--seed`` and ``--horizon``."""
    if getattr(opts, "run", None):
        args = ["--run", str(opts.run)]
    else:
        args = chosen_one(opts).option_args(opts)
    for name in ("seed", "horizon"):
        if getattr(opts, name, None) is not None:
            args += [f"--{name}", str(getattr(opts, name))]
    return args


def from_description(doc: Any):
    """The spec of a run's description (what :meth:`RunSpec.describe` gave, as a RunInfo
    carries it): the first kind that claims it."""
    if not isinstance(doc, dict):
        raise MessageError(f"must be a map, got {type(doc).__name__}", field="scenario")
    for cls in _ordered():
        if cls.claims(doc):
            return cls.from_description(doc)
    raise MessageError("no kind of run recognises this description", field="scenario")


def from_run_info(info):
    """The spec a :class:`~tubempc.wire.messages.RunInfo` announces."""
    return from_description(info.scenario)


def as_spec(what: Any):
    """A spec of a spec, or of what a kind is built from (a
    :class:`~tubempc.scenario.Scenario`, a :class:`~tubempc.systems.System`, ...)."""
    if isinstance(what, RunSpec):
        return what
    for cls in _ordered():
        spec = cls.of(what)
        if spec is not None:
            return spec
    raise TypeError(
        f"expected a scenario, a system or a RunSpec, got {type(what).__name__}"
    )


def read_description(path) -> RunSpec:
    """The spec of a run description file (JSON: what :meth:`RunSpec.describe` gives, e.g.
    ``{"kind": "toy", ...}``, or a recording's ``RunInfo.scenario``)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TubeMPCError(f"{p}: no such run description file") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise TubeMPCError(f"{p}: not a JSON run description: {exc}") from exc
    try:
        return from_description(doc)
    except MessageError as exc:
        raise TubeMPCError(f"{p}: {exc}") from exc
