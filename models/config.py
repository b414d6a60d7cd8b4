"""Configuration files: a TOML file read in one place, and a table of it (or of JSON) turned into a
config dataclass, with one clear error for a missing file, bad TOML, an unknown key or a bad value.

A dataclass is the one home of its defaults: `from_table` fills only the keys a table gives, turns
lists into tuples for tuple fields and nested tables into the dataclass a field holds, and lets the
dataclass's own checks (`__post_init__`) judge the values. `to_toml` writes a config back as a table.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from pathlib import Path

from models.errors import InvalidValue


def read_toml(path: str | Path) -> dict:
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InvalidValue(f"config file {path} does not exist; give the path of a TOML file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise InvalidValue(f"cannot read the config file {path} ({getattr(error, 'strerror', None) or error}); "
                           f"give the path of a TOML file") from None
    except tomllib.TOMLDecodeError as error:
        raise InvalidValue(f"config file {path} is not valid TOML: {error}") from None


def from_table(config_class, table, name: str, base=None):
    """`config_class` (or `base`, an instance, with these fields replaced) from `table`; `name` is the
    table's name in errors (e.g. "[lever_pull]")."""
    if not isinstance(table, dict):
        raise InvalidValue(f"{name} must be a table of {config_class.__name__} fields, got {table!r}")
    hints = typing.get_type_hints(config_class)
    known = {f.name for f in dataclasses.fields(config_class)}
    unknown = set(table) - known
    if unknown:
        raise InvalidValue(f"unknown {name} key(s) {sorted(unknown)}; known: {sorted(known)}")
    values = {}
    for key, value in table.items():
        hint = hints[key]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = from_table(hint, value, f"{name[:-1]}.{key}]" if name.endswith("]") else f"{name}.{key}")
        elif typing.get_origin(hint) is tuple and isinstance(value, list):
            value = tuple(value)
        values[key] = value
    try:
        return dataclasses.replace(base, **values) if base is not None else config_class(**values)
    except TypeError as error:  # a value of a kind no field takes (e.g. a table where a number goes)
        raise InvalidValue(f"{name}: {error}") from None


def to_toml(config, name: str, extra: dict | None = None) -> str:
    """The config as a TOML table `[name]` (nested dataclasses as `[name.field]` tables), with the
    `extra` keys of the table after its fields."""
    plain, nested = [], []
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if dataclasses.is_dataclass(value):
            nested.append(to_toml(value, f"{name}.{field.name}"))
        else:
            plain.append(f"{field.name} = {_toml_value(value)}")
    plain += [f"{key} = {_toml_value(value)}" for key, value in (extra or {}).items()]
    return "\n".join([f"[{name}]", *plain, ""]) + "".join("\n" + table for table in nested)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float) and not math.isfinite(value):
        return ("" if value > 0 else "-") + "inf" if math.isinf(value) else "nan"
    if isinstance(value, (int, float)):
        return repr(value)
    if value is None:
        raise InvalidValue("TOML has no null: a config field holding None cannot be written")
    return _toml_value(str(value))
