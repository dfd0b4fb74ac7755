"""The error tree of smc-hil.

A ``UserError`` is a mistake the user can fix (bad file, key, value, flag): the CLI prints its
message on one line and exits with status 2, never a traceback. Everything else is a bug or an
environment failure and keeps its traceback.
"""


class SmcHilError(Exception):
    """Base of every error raised on purpose by smc-hil."""


class UserError(SmcHilError):
    """A fixable mistake in the user's input; the CLI prints it and exits 2."""

    exit_status = 2


class ConfigError(UserError):
    """A configuration value that is missing, unknown, of the wrong type or out of range.

    The message names the file, the dotted key, the offending value and what is allowed.
    """

    def __init__(self, source: str, key: str, problem: str, allowed: str = "") -> None:
        self.source, self.key, self.problem, self.allowed = source, key, problem, allowed
        text = f"{source}: {key}: {problem}"
        if allowed:
            text += f" (allowed: {allowed})"
        super().__init__(text)
