"""Typed access to parsed YAML with errors that name the file, the key path and the expectation.

Used by every YAML reader in psn (configs, scenarios, calibration files) so that all of them
reject bad input the same way: an unknown key, a missing key, a wrong type and a value out of
range each give a :class:`~psn_daemon.errors.ConfigError`, never a traceback.
"""

from __future__ import annotations

import contextlib
import difflib
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from psn_daemon.errors import ConfigError

_MISSING: Any = object()


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader, stricter and closer to YAML 1.2 where 1.1 surprises users:

    - a key repeated in one mapping is an error (PyYAML silently keeps the last one);
    - ``1e5`` and ``-2E-3`` are floats (YAML 1.1 wants ``1.0e5``; without this they would be
      strings and fail with a confusing "expected a number, got a string").
    """


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False) -> Any:
    seen: dict[Any, yaml.Node] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            first = seen.get(key)
        except TypeError:          # unhashable key: let PyYAML report it
            first = None
        if first is not None:
            raise yaml.constructor.ConstructorError(
                None, None,
                f"duplicate key {key!r} (first at line {first.start_mark.line + 1})",
                key_node.start_mark)
        if first is None:
            with contextlib.suppress(TypeError):
                seen[key] = key_node
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def loads_yaml(text: str, source: str) -> Any:
    """Parse YAML text; syntax errors and duplicate keys become a :class:`ConfigError` that
    names ``source`` and the line and column."""
    try:
        return yaml.load(text, Loader=_StrictLoader)   # a SafeLoader subclass: no tags run code
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"malformed YAML{where}: {problem}", path=source) from exc


def load_yaml(path: str | Path) -> Any:
    """Parse a YAML file, turning I/O and syntax errors into :class:`ConfigError`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read file ({exc.strerror or exc})", path=str(p)) from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text ({exc.reason} at byte {exc.start})",
                          path=str(p)) from exc
    return loads_yaml(text, str(p))


@dataclass(frozen=True)
class Node:
    """A parsed YAML value together with where it came from (file and dotted key path)."""

    value: Any
    file: str
    key: str = ""

    def error(self, message: str) -> ConfigError:
        return ConfigError(message, path=self.file, key=self.key or "<top level>")

    def child(self, name: str | int, value: Any) -> Node:
        if isinstance(name, int):
            key = f"{self.key}[{name}]"
        else:
            key = f"{self.key}.{name}" if self.key else name
        return Node(value, self.file, key)

    # -- containers ---------------------------------------------------------------------------

    def mapping(self, required: Iterable[str] = (), optional: Iterable[str] = ()) -> Fields:
        """Check that this is a mapping with exactly the allowed keys and return its fields."""
        if not isinstance(self.value, Mapping):
            raise self.error(f"expected a mapping, got {_type_name(self.value)}")
        required = list(required)
        allowed = set(required) | set(optional)
        for k in self.value:
            if not isinstance(k, str):
                raise self.error(f"keys must be strings, got {k!r}")
            if k not in allowed:
                raise self.child(k, None).error(_unknown_key_message(k, allowed))
        for k in required:
            if k not in self.value:
                raise self.child(k, None).error("missing required key")
        return Fields(self)

    def sequence(self, *, min_len: int = 0) -> list[Node]:
        if not isinstance(self.value, Sequence) or isinstance(self.value, str | bytes):
            raise self.error(f"expected a list, got {_type_name(self.value)}")
        if len(self.value) < min_len:
            raise self.error(f"expected at least {min_len} entries, got {len(self.value)}")
        return [self.child(i, v) for i, v in enumerate(self.value)]

    # -- scalars ------------------------------------------------------------------------------

    def as_float(
        self,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
        unit: str = "",
    ) -> float:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.error(f"expected a number{_unit(unit)}, got {_type_name(v)} {v!r}")
        try:
            f = float(v)
        except OverflowError:
            f = math.inf
        if not math.isfinite(f):
            raise self.error(f"expected a finite number{_unit(unit)}, got {v!r}")
        if lo is not None and (f < lo or (lo_open and f == lo)):
            rel = ">" if lo_open else ">="
            raise self.error(f"expected a value {rel} {lo}{_unit(unit)}, got {f}")
        if hi is not None and f > hi:
            raise self.error(f"expected a value <= {hi}{_unit(unit)}, got {f}")
        return f

    def as_int(self, *, lo: int | None = None, hi: int | None = None) -> int:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(f"expected an integer, got {_type_name(v)} {v!r}")
        if lo is not None and v < lo:
            raise self.error(f"expected an integer >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise self.error(f"expected an integer <= {hi}, got {v}")
        return int(v)

    def as_str(self, *, choices: Iterable[str] | None = None) -> str:
        v = self.value
        if not isinstance(v, str) or not v:
            raise self.error(f"expected a non-empty string, got {_type_name(v)} {v!r}")
        if choices is not None:
            choices = list(choices)
            if v not in choices:
                raise self.error(f"expected one of {', '.join(choices)}, got {v!r}")
        return v

    def as_bool(self) -> bool:
        if not isinstance(self.value, bool):
            raise self.error(f"expected true or false, got {_type_name(self.value)} {self.value!r}")
        return self.value

    def as_floats(
        self, n: int | None = None, *, lo: float | None = None, lo_open: bool = False, unit: str = ""
    ) -> tuple[float, ...]:
        items = self.sequence()
        if n is not None and len(items) != n:
            raise self.error(f"expected a list of {n} numbers{_unit(unit)}, got {len(items)}")
        return tuple(it.as_float(lo=lo, lo_open=lo_open, unit=unit) for it in items)


@dataclass(frozen=True)
class Fields:
    """The checked fields of a mapping :class:`Node`."""

    node: Node

    def __contains__(self, name: str) -> bool:
        return name in self.node.value

    def get(self, name: str, default: Any = _MISSING) -> Node:
        if name in self.node.value:
            return self.node.child(name, self.node.value[name])
        if default is _MISSING:
            raise self.node.child(name, None).error("missing required key")
        return self.node.child(name, default)

    def opt(self, name: str) -> Node | None:
        """The field as a node, or None when it is absent or explicitly null."""
        if name in self.node.value and self.node.value[name] is not None:
            return self.node.child(name, self.node.value[name])
        return None


def _type_name(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, Mapping):
        return "a mapping"
    if isinstance(v, list):
        return "a list"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, int | float):
        return "a number"
    return type(v).__name__


def _unit(unit: str) -> str:
    return f" (in {unit})" if unit else ""


_UNIT_SUFFIXES = ("_deg", "_rad", "_m", "_cm", "_mm", "_hz", "_s", "_ms", "_us")


def _unknown_key_message(key: str, allowed: set[str]) -> str:
    msg = f"unknown key {key!r}"
    stem = key
    for suf in _UNIT_SUFFIXES:
        if key.endswith(suf):
            stem = key[: -len(suf)]
            break
    if stem != key and stem in allowed:
        return msg + f"; {stem!r} is in mm or s already (units inside psn are mm, s, rad)"
    same_stem = sorted(a for a in allowed if a.startswith(stem + "_"))
    if same_stem:
        return msg + f"; this key takes its unit in the name: use {' or '.join(same_stem)}"
    close = difflib.get_close_matches(key, sorted(allowed), n=1)
    if close:
        return msg + f"; did you mean {close[0]!r}?"
    return msg + f"; allowed keys: {', '.join(sorted(allowed))}"
