"""The error hierarchy. Every error a user can cause is an ``AnnotatorError``.

The CLI prints ``str(err)`` on one line and exits 2; anything else is a bug and exits 1.
Messages name the culprit (file, topic, key, frame) and say what to do.
"""

from __future__ import annotations


class AnnotatorError(Exception):
    """Root of every expected, user-facing error."""

    exit_code = 2

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:  # one line, always
        return " ".join(self.message.split())


class ConfigError(AnnotatorError):
    """A pipeline TOML is missing, malformed, has an unknown key or a wrong type."""


class LogError(AnnotatorError):
    """A log file cannot be read: not a log, truncated, empty, unsupported."""


class TopicError(AnnotatorError):
    """A required topic is missing, empty, or carries the wrong message type."""


class StampError(AnnotatorError):
    """Time stamps are non-monotonic, duplicated or on an unusable clock."""


class AlignmentError(AnnotatorError):
    """Streams cannot be aligned (no overlap, gaps beyond tolerance, missing joints)."""


class RobotModelError(AnnotatorError):
    """The URDF is missing, malformed, or lacks a joint or link the pipeline names."""


class GeometryError(AnnotatorError):
    """Intrinsics, extrinsics or depth are missing or unusable."""


class DetectorError(AnnotatorError):
    """A detector back-end cannot run (missing weights, missing extra, bad file)."""


class GeneratorError(AnnotatorError):
    """A CoT generator back-end cannot run (server unreachable, bad config)."""


class WorkdirError(AnnotatorError):
    """The work folder lacks a stage's output, or holds output from another config."""


class SchemaError(AnnotatorError):
    """A table does not match its declared schema or has an unknown schema version."""


class ValidationError(AnnotatorError):
    """``annotate validate`` found a problem in a shard folder."""


class MissingExtraError(AnnotatorError):
    """An optional dependency is not installed; the message names the extra."""

    def __init__(self, package: str, extra: str, purpose: str) -> None:
        super().__init__(
            f"{purpose} needs the '{package}' package: pip install 'graphcot-annotator[{extra}]'"
        )


class ExportError(AnnotatorError):
    """A shard folder cannot be exported (or a LeRobot dataset read): missing, malformed, unsupported."""
