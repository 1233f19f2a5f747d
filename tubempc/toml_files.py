"""The TOML files of scenarios and systems: a shipped name or a path read and parsed
(:func:`read_toml`), and each table's keys checked, every value read by type and bounds and
named ``<table>.<key>`` when refused (:class:`Section`, :func:`number`). What both file
formats share, so that neither imports the other."""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

from .errors import ScenarioError

__all__ = ["Section", "number", "list_shipped", "read_toml"]


class Section:
    """One table of a file: its keys checked against ``allowed``, each value read by type and
    bounds and named ``<table>.<key>`` in the error."""

    def __init__(self, data: dict, name: str, allowed: tuple[str, ...]):
        if not isinstance(data, dict):
            raise ScenarioError(f"must be a table, got {type(data).__name__}", field=name)
        unknown = sorted(set(data) - set(allowed))
        if unknown:
            raise ScenarioError(
                f"unknown key {unknown[0]!r} (allowed: {', '.join(allowed)})",
                field=f"{name}.{unknown[0]}",
            )
        self.data = data
        self.name = name

    def field(self, key: str) -> str:
        return f"{self.name}.{key}"

    def has(self, key: str) -> bool:
        return key in self.data

    def number(self, key, default, lo=None, hi=None, lo_open=False, hi_open=False) -> float:
        if key not in self.data:
            return default
        return number(self.data[key], self.field(key), lo, hi, lo_open, hi_open)

    def integer(self, key, default, lo=None, hi=None):
        if key not in self.data:
            return default
        value = self.data[key]
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(
                f"must be an integer, got {type(value).__name__} {value!r}", field=self.field(key)
            )
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise ScenarioError(f"must be in [{lo}, {hi}], got {value!r}", field=self.field(key))
        return value

    def string(self, key, default, choices=None) -> str | None:
        if key not in self.data:
            return default
        value = self.data[key]
        if not isinstance(value, str):
            raise ScenarioError(
                f"must be a string, got {type(value).__name__} {value!r}", field=self.field(key)
            )
        if choices is not None and value not in choices:
            raise ScenarioError(
                f"must be one of {', '.join(choices)}, got {value!r}", field=self.field(key)
            )
        return value

    def vector(self, key, default, n, lo=None, hi=None, lo_open=False) -> tuple[float, ...]:
        if key not in self.data:
            return default
        value = self.data[key]
        name = self.field(key)
        if not isinstance(value, list) or len(value) != n:
            raise ScenarioError(f"must be a list of {n} numbers, got {value!r}", field=name)
        out = []
        for i, x in enumerate(value):
            try:
                out.append(number(x, name, lo, hi, lo_open, False))
            except ScenarioError as exc:
                raise ScenarioError(
                    f"element {i}: {exc.args[0][len(name) + 2 :]}", field=name
                ) from None
        return tuple(out)


def number(value, name, lo=None, hi=None, lo_open=False, hi_open=False) -> float:
    """``value`` as a finite float within the bounds, or :class:`ScenarioError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"must be a number, got {type(value).__name__} {value!r}", field=name)
    value = float(value)
    if not math.isfinite(value):
        raise ScenarioError(f"must be finite, got {value!r}", field=name)
    if lo is not None and (value < lo or (lo_open and value == lo)):
        raise ScenarioError(f"must be {'>' if lo_open else '>='} {lo}, got {value!r}", field=name)
    if hi is not None and (value > hi or (hi_open and value == hi)):
        raise ScenarioError(f"must be {'<' if hi_open else '<='} {hi}, got {value!r}", field=name)
    return value


def list_shipped(folder: str) -> list[str]:
    """Names of the TOML files shipped in ``tubempc/<folder>``."""
    root = resources.files("tubempc") / folder
    return sorted(p.name[: -len(".toml")] for p in root.iterdir() if p.name.endswith(".toml"))


def read_toml(name_or_path, folder: str, what: str, error=ScenarioError, hint: str = ""):
    """A shipped name (``tubempc/<folder>/<name>.toml``) or a path to a TOML file, parsed.

    Returns ``(data, base_dir, stem, origin)``; ``base_dir`` resolves relative paths inside the
    file. Raises ``error`` for an unknown name, a missing or unreadable file, invalid TOML;
    ``what`` names the kind of file in the messages ("scenario", "system").
    """
    text_path = str(name_or_path)
    is_path = isinstance(name_or_path, Path) or text_path.endswith(".toml") or "/" in text_path
    if is_path:
        path = Path(name_or_path)
        if not path.is_file():
            raise error(f"{what} file not found: {path}")
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise error(f"cannot read {what} file {path}: {exc}") from exc
        base_dir, stem, origin = path.parent, path.stem, str(path)
    else:
        resource = resources.files("tubempc") / folder / f"{text_path}.toml"
        if not resource.is_file():
            raise error(
                f"unknown {what} {text_path!r}; shipped: {', '.join(list_shipped(folder))}{hint}"
            )
        raw = resource.read_bytes()
        with resources.as_file(resource) as p:
            base_dir = Path(p).parent
        stem, origin = text_path, f"shipped {what} {text_path!r}"
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise error(f"invalid TOML in {origin}: {exc}") from exc
    return data, base_dir, stem, origin
