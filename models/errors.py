"""Errors a user can cause and fix: a bad config value, a missing device, an unreachable target, a
malformed packet. The command line shows these as one line; anything else is a bug and shows as
a traceback."""

import dataclasses
import math


class UserError(Exception):
    """A problem the user can fix; the message names it and the fix."""


class InvalidValue(UserError, ValueError):
    """A value given to Mimir (config, argument, reading, file) that it cannot take."""


class DeviceFault(UserError, RuntimeError):
    """A device (servo bus, camera, lever link) that is missing or failed."""


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


_KINDS = {
    "bool": ("true or false", lambda v: isinstance(v, bool)),
    "int": ("a whole number", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    "float": ("a finite number", _is_number),
    "str": ("text", lambda v: isinstance(v, str)),
    "tuple[float, float]": ("two finite numbers", lambda v: isinstance(v, tuple) and len(v) == 2
                            and all(_is_number(x) for x in v)),
}


def check_fields(config, what: str) -> None:
    """Every field of a dataclass `config` declared bool, int, float, str or tuple[float, float] holds
    a value of that kind (floats finite: NaN and inf are refused everywhere); `what` names the config."""
    for field in dataclasses.fields(config):
        kind = field.type if isinstance(field.type, str) else getattr(field.type, "__name__", "")
        if kind not in _KINDS:
            continue
        description, holds = _KINDS[kind]
        value = getattr(config, field.name)
        if not holds(value):
            raise InvalidValue(f"{what} {field.name} must be {description}, got {value!r}")
