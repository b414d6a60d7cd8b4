"""What the command groups share: argument types, flags made from a config dataclass, JSON output."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import typing
from pathlib import Path

from models.errors import InvalidValue


def seed(text: str) -> int:
    """A random seed: numpy's generators take whole numbers >= 0."""
    return _whole_number(text, 0)


def positive_int(text: str) -> int:
    return _whole_number(text, 1)


def count(text: str) -> int:
    """How many of something, none allowed."""
    return _whole_number(text, 0)


def path(text: str) -> Path:
    """A file or folder name: the operating system takes any but one with a null byte."""
    if "\x00" in text:
        raise argparse.ArgumentTypeError(f"{text!r} cannot be a file name (it holds a null byte)")
    return Path(text)


def _whole_number(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= {least}, got {text}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"must be a whole number >= {least}, got {text}")
    return value


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _argument_type(hint) -> typing.Callable[[str], object]:
    """The argparse type of a dataclass field's annotation (int, float, str, Path, or X | None)."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    hint = args[0] if args else hint
    return {int: int, float: finite_float, str: str, Path: path}[hint]


def add_fields(parser: argparse.ArgumentParser, config_class, helps: dict[str, str],
               choices: dict[str, tuple] | None = None, skip: tuple[str, ...] = ()) -> None:
    """One flag per field of `config_class` (--field-name), defaulting to None so the dataclass's own
    default stays its one home; `dataclass_from(args, config_class)` builds the config back."""
    hints = typing.get_type_hints(config_class)
    for field in dataclasses.fields(config_class):
        if field.name in skip:
            continue
        default = field.default if field.default is not dataclasses.MISSING else None
        flag, hint, text = f"--{field.name.replace('_', '-')}", hints[field.name], helps.get(field.name, "")
        if hint is bool:  # --no-field-name too: a flag can turn off what a recipe turns on
            parser.add_argument(flag, dest=field.name, action=argparse.BooleanOptionalAction, default=None, help=text)
        elif typing.get_origin(hint) is tuple:  # tuple[str, ...]: the flag repeated
            parser.add_argument(flag, dest=field.name, action="append", default=None, help=f"{text} (repeat)")
        else:
            parser.add_argument(flag, dest=field.name, type=_argument_type(hint), default=None,
                                choices=(choices or {}).get(field.name), help=f"{text} (default {default})".strip())


def given_fields(args: argparse.Namespace, config_class) -> dict:
    """The fields of `config_class` whose flags (made by `add_fields`) were given, repeated ones as tuples."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(config_class)
             if getattr(args, f.name, None) is not None}
    return {name: tuple(value) if isinstance(value, list) else value for name, value in given.items()}


def dataclass_from(args: argparse.Namespace, config_class):
    """`config_class` from the flags `add_fields` made (those given)."""
    return config_class(**given_fields(args, config_class))


def env_options(pairs: list[str] | None) -> dict:
    """KEY=VALUE environment options; values are read as JSON when they parse, else as text."""
    options = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise InvalidValue(f"environment option {pair!r} is not KEY=VALUE")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def write_json(path: Path | None, figures: dict) -> None:
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(figures, indent=2) + "\n")
    except OSError as error:
        raise InvalidValue(f"cannot write {path} ({error.strerror}); give another --json path") from None
    print(f"wrote {path}")


OUTPUT_FILES = ("json", "png", "screenshot", "write_config", "key_file", "recovered_log")  # flags naming a file a command writes
OUTPUT_FOLDERS = ("run_dir", "out_folder")  # and folders


def check_outputs(args: argparse.Namespace) -> None:
    """Every file or folder a command will write can be written, refused before the command runs
    (not after an hour of evaluation)."""
    for name in OUTPUT_FILES + OUTPUT_FOLDERS:
        path = getattr(args, name, None)
        if path is None:
            continue
        path = Path(path)
        folder = path if name in OUTPUT_FOLDERS else path.parent
        if name in OUTPUT_FILES and path.is_dir():
            raise InvalidValue(f"--{name.replace('_', '-')} {path} is a folder; give a file's path")
        existing = next((p for p in (folder, *folder.parents) if p.exists()), Path("."))
        if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
            raise InvalidValue(f"cannot write {path}: {existing} is not a folder this user may write in")
