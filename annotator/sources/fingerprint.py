"""Where a log is, and the check that it is still the content ingest read, for the stages that read it
again after ingest (the shard stage reads the colour and depth payloads from the log).

The log's identity (a content digest of every byte, computed during ingest's own read, and each file's
size and mtime) is ``sources.digest``'s, recorded in the ingest marker (``DONE.json`` ``"source"``).
``log_fingerprint`` is what ``ingest/metadata.json`` records beside it (``source_fingerprint``: the
absolute path and each file's size and mtime, cheap to compare); ``verify_log_unchanged`` checks a log
against both before its payloads are read.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from annotator.errors import LogError
from annotator.sources.digest import LogIdentity, stat_identity


def log_fingerprint(log: Path) -> dict[str, Any]:
    """The log's absolute path and ``[name, size, mtime_ns]`` of each of its files."""
    p = Path(log).resolve()
    return {"path": str(p), "files": [list(f) for f in stat_identity(p)]}


def verify_log_unchanged(log: Path, recorded: dict[str, Any] | None, identity: Any = None) -> None:
    """LogError (one line, naming the log) when ``log`` is gone, or differs from what ingest read:
    ``identity`` is the ingest marker's ``"source"`` (``LogIdentity`` JSON: sizes and mtimes equal, the
    log is unchanged; sizes equal and an mtime not, the content digest decides); ``recorded`` the
    metadata's fingerprint (sizes compared where no identity was recorded)."""
    p = Path(log)
    if not p.exists():
        raise LogError(
            f"{p}: the log was moved or deleted since ingest; its colour and depth images are read from it "
            "(ingest indexes them) - put it back, or pass its new path to 'annotate run' or 'annotate ingest'"
        )
    changed = LogError(
        f"{p}: the log changed since ingest (its size or content); its colour and depth images are read "
        "from it - put the original back, or rerun 'annotate ingest --force' and the later stages"
    )
    try:
        ident = LogIdentity.from_json(identity)
        if ident is not None:
            if not ident.matches(p):
                raise changed
            return
        if recorded is not None:
            sizes = [tuple(f[:2]) for f in stat_identity(p)]
            if sizes != [tuple(f[:2]) for f in recorded.get("files", [])]:
                raise changed
    except OSError as err:
        raise LogError(f"{p}: cannot be read since ingest ({err.strerror}); check it and its permissions") from err
