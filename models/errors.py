"""Errors a user can cause and fix: a bad config value, a missing device, an unreachable target, a
malformed packet. The command line shows these as one line; anything else is a bug and shows as
a traceback."""


class UserError(Exception):
    """A problem the user can fix; the message names it and the fix."""


class InvalidValue(UserError, ValueError):
    """A value given to Mimir (config, argument, reading, file) that it cannot take."""


class DeviceFault(UserError, RuntimeError):
    """A device (servo bus, camera, lever link) that is missing or failed."""
