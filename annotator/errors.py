"""The error hierarchy. Every error a user can cause is an ``AnnotatorError``.

The CLI prints ``str(err)`` on one line and exits 2; anything else is a bug and exits 1.
Messages name the culprit (file, topic, key, frame) and say what to do.
"""

from __future__ import annotations


class AnnotatorError(Exception):
    """Root of every expected, user-facing error."""

    exit_code = 2
    # The word the CLI prints before the message.
    label = "error"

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


class StorageError(AnnotatorError):
    """A folder or file we must write cannot be: full disk, read-only, no permission, a file where a
    folder is expected, a symlink loop. The message names the path and says what to do."""


class Interrupted(AnnotatorError):
    """The run was stopped by SIGINT (Ctrl-C) or SIGTERM; nothing is recorded as failed."""

    label = "interrupted"

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.exit_code = 128 + signum


# errno -> what to do, for the OSErrors the user's machine causes (anything else stays a bug).
_STORAGE_HINTS = {
    "ENOSPC": "the disk is full; free space or choose a folder on another disk",
    "EDQUOT": "the disk quota is exceeded; free space or choose a folder on another disk",
    "EROFS": "the filesystem is read-only; choose a writable folder",
    "EACCES": "permission denied; fix the folder's permissions or choose another folder",
    "EPERM": "operation not permitted; fix the folder's permissions or choose another folder",
    "ENOTDIR": "a part of the path is a file, not a folder; choose another path",
    "EISDIR": "is a folder where a file is expected; choose another path",
    "ELOOP": "a symlink loop; fix or remove the link",
    "ENAMETOOLONG": "the path is too long; choose a shorter one",
    "EBUSY": "the path is in use (a mount point?); choose another path",
    "EXDEV": "a rename across filesystems; keep the folder and its parent on one filesystem",
    "EIO": "an I/O error from the disk; check the disk",
}


def storage_error(err: OSError) -> StorageError | None:
    """The one-line user error of an OSError caused by the machine (disk, permissions, paths), else None."""
    import errno

    name = errno.errorcode.get(err.errno or -1, "")
    hint = _STORAGE_HINTS.get(name)
    if hint is None:
        return None
    where = err.filename if err.filename is not None else "a file"
    if err.filename2 is not None:
        where = f"{err.filename} -> {err.filename2}"
    return StorageError(f"{where}: {err.strerror or name}: {hint}")
