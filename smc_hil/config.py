"""Configuration resolved in one place: TOML files checked against declared schemas.

A schema is a nested ``dict`` whose leaves are :class:`Field` objects. Schemas carry types,
ranges, choices and units only; every tunable *value* lives in a TOML file under
``hil_configs/`` (or is given on the command line with ``--set key=value``), never in code.

>>> schema = {"plant": {"mu": Field(float, lo=0.0, unit="1")}}
>>> check({"plant": {"mu": 0.15}}, schema, "x.toml")
{'plant': {'mu': 0.15}}
>>> check({"plant": {"mu": -1.0}}, schema, "x.toml")
Traceback (most recent call last):
...
smc_hil.errors.ConfigError: x.toml: plant.mu: value -1.0 is below 0.0 (allowed: float >= 0.0 [1])
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from smc_hil.errors import ConfigError
from smc_hil.paths import shipped_path

Schema = dict[str, Any]


class OptionalTable(dict):
    """A table of a schema that may be absent as a whole (e.g. ``[cia402]``); when present,
    its keys are checked as in any table."""


@dataclass(frozen=True)
class Field:
    """One leaf of a schema.

    kind: ``float``, ``int``, ``bool``, ``str`` or ``list`` (of floats).
    lo, hi: inclusive bounds for numbers; lo_open/hi_open make them exclusive.
    choices: allowed values for strings (or numbers).
    optional: the key may be absent (then it is absent from the result too).
    unit, doc: shown in errors and in ``check-config`` output.
    """

    kind: type
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple | None = None
    optional: bool = False
    unit: str = ""
    doc: str = ""

    def allowed(self) -> str:
        """Human-readable description of the allowed values."""
        if self.choices is not None:
            return ", ".join(str(c) for c in self.choices)
        text = self.kind.__name__
        if self.lo is not None:
            text += f" {'>' if self.lo_open else '>='} {self.lo}"
        if self.hi is not None:
            text += f" {'<' if self.hi_open else '<='} {self.hi}"
        if self.unit:
            text += f" [{self.unit}]"
        return text


def load_toml(path: str | Path) -> dict:
    """Read a TOML file; a missing file or a syntax error is a :class:`ConfigError`.

    A relative ``hil_configs/...`` path that does not exist is read from the shipped configs
    (:func:`smc_hil.paths.shipped_path`), so the documented commands work from any directory.
    """
    path = shipped_path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(path), "(file)", "no such file") from None
    except IsADirectoryError:
        raise ConfigError(str(path), "(file)", "is a directory, expected a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "(syntax)", str(exc)) from None


def check(data: dict, schema: Schema, source: str, prefix: str = "") -> dict:
    """Validate ``data`` against ``schema`` and return a checked deep copy.

    Unknown keys, missing required keys, wrong types and out-of-range values raise
    :class:`ConfigError` naming ``source``, the dotted key, the value and what is allowed.
    Integers are accepted where floats are expected (and converted).
    """
    if not isinstance(data, dict):
        raise ConfigError(source, prefix.rstrip(".") or "(top)", f"expected a table, got {data!r}")
    unknown = sorted(set(data) - set(schema))
    if unknown:
        key = prefix + unknown[0]
        raise ConfigError(source, key, "unknown key", ", ".join(sorted(schema)) or "no keys")
    result: dict = {}
    for name, sub in schema.items():
        key = prefix + name
        if isinstance(sub, dict):
            if name in data:
                result[name] = check(data[name], sub, source, key + ".")
            elif isinstance(sub, OptionalTable):
                pass  # an optional table that is absent stays absent
            elif _all_optional(sub):
                result[name] = {}
            else:
                raise ConfigError(source, key, "missing table")
            continue
        if name not in data:
            if sub.optional:
                continue
            raise ConfigError(source, key, "missing key", sub.allowed())
        result[name] = check_value(data[name], sub, source, key)
    return result


def _all_optional(schema: Schema) -> bool:
    return all(_all_optional(s) if isinstance(s, dict) else s.optional for s in schema.values())


def check_value(value: Any, field: Field, source: str, key: str) -> Any:
    """Check one value against its field; return it converted to the field's kind."""
    value = _coerce_kind(value, field, source, key)
    if field.choices is not None and value not in field.choices:
        raise ConfigError(source, key, f"value {value!r} is not allowed", field.allowed())
    if field.kind in (int, float):
        _check_range(value, field, source, key)
    if field.kind is list:
        for item in value:
            _check_range(item, field, source, key)
    return value


def _coerce_kind(value: Any, field: Field, source: str, key: str) -> Any:
    kind = field.kind
    bad = ConfigError(source, key, f"value {value!r} is not {_article(kind)}", field.allowed())
    if kind is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad
        if not math.isfinite(value):
            raise ConfigError(source, key, f"value {value!r} is not finite", field.allowed())
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise bad
        return value
    if kind is list:
        if not isinstance(value, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        ):
            raise ConfigError(source, key, f"value {value!r} is not a list of numbers", field.allowed())
        return [float(v) for v in value]
    raise TypeError(f"unsupported field kind {kind!r}")


def _article(kind: type) -> str:
    return {int: "an int", float: "a float", bool: "a bool (true/false)", str: "a string"}.get(
        kind, f"a {kind.__name__}")


def _check_range(value: float, field: Field, source: str, key: str) -> None:
    # an open bound equal to the value is "not above", never "below" (0.0 is not below 0.0)
    if field.lo is not None and value < field.lo:
        raise ConfigError(source, key, f"value {value!r} is below {field.lo}", field.allowed())
    if field.lo is not None and field.lo_open and value == field.lo:
        raise ConfigError(source, key, f"value {value!r} is not above {field.lo}", field.allowed())
    if field.hi is not None and value > field.hi:
        raise ConfigError(source, key, f"value {value!r} is above {field.hi}", field.allowed())
    if field.hi is not None and field.hi_open and value == field.hi:
        raise ConfigError(source, key, f"value {value!r} is not below {field.hi}", field.allowed())


def parse_override(item: str) -> tuple[str, str]:
    """Split one ``--set key=value`` item into its dotted key and raw text."""
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError("--set", item, "expected key=value, e.g. plant.mu=0.2")
    return key.strip(), raw.strip()


def lookup_field(schema: Schema, dotted: str, source: str = "--set") -> Field:
    """Return the schema field of a dotted key, or raise naming the keys allowed there."""
    node: Any = schema
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            where = ".".join(parts[:i]) or "top level"
            allowed = ", ".join(sorted(node)) if isinstance(node, dict) else "no sub-keys"
            raise ConfigError(source, dotted, f"unknown key at {where}", allowed)
        node = node[part]
    if isinstance(node, dict):
        raise ConfigError(source, dotted, "is a table, not a value", ", ".join(sorted(node)))
    return node


def parse_raw(raw: str, field: Field, source: str, key: str) -> Any:
    """Turn the text of a ``--set`` value into the field's kind (TOML literal syntax)."""
    if field.kind is str:
        text = raw[1:-1] if len(raw) >= 2 and raw[0] == raw[-1] and raw[0] in "\"'" else raw
        return check_value(text, field, source, key)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        raise ConfigError(source, key, f"value {raw!r} is not {_article(field.kind)}",
                          field.allowed()) from None
    return check_value(value, field, source, key)


def apply_overrides(data: dict, items: Iterable[str], schema: Schema, source: str = "--set") -> dict:
    """Return a copy of ``data`` with ``key=value`` items applied, each checked against ``schema``."""
    result = copy.deepcopy(data)
    for item in items:
        key, raw = parse_override(item)
        field = lookup_field(schema, key, source)
        node = result
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = parse_raw(raw, field, source, key)
    return result


def describe(data: dict, schema: Schema, prefix: str = "") -> list[str]:
    """Lines ``key = value  # unit, doc`` for printing a resolved configuration."""
    lines = []
    for name, sub in schema.items():
        if name not in data:
            continue
        if isinstance(sub, dict):
            lines += describe(data[name], sub, prefix + name + ".")
            continue
        note = ", ".join(x for x in (sub.unit, sub.doc) if x)
        lines.append(f"{prefix}{name} = {data[name]!r}" + (f"  # {note}" if note else ""))
    return lines
