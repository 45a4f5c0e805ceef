"""Errors that reach the user as one line, never as a traceback."""


class AegisError(Exception):
    """Base class for errors caused by bad input: the CLI prints the message and exits 2."""

    exit_code = 2


class ConfigError(AegisError):
    """A config field is missing, unknown, of the wrong type or out of range."""


class DataError(AegisError):
    """A dataset file is missing, malformed or does not fit its task."""


class NonFiniteLossError(RuntimeError):
    """A loss became NaN or inf during training; the message names the loss and the step."""

    exit_code = 1
