"""Error types. Every user-facing failure is a :class:`TomgsError` whose message is one line that
names the offending file, topic or value; the CLI prints it and exits non-zero."""


class TomgsError(Exception):
    """Base class of errors reported to the user as ``error: <message>`` (exit code 1)."""


class InputError(TomgsError, ValueError):
    """Bad or unreadable input data (files, topics, calibration, timestamps)."""


class MissingArtifactError(TomgsError, FileNotFoundError):
    """A stage's required input artifact is missing (an earlier stage has not run)."""


class MissingWeightsError(TomgsError, FileNotFoundError):
    """Model weights are not available locally; the message says what is expected and where."""


class TrackingFailure(TomgsError):
    """The tracker could not produce a trustworthy trajectory (the message names the frame range)."""
