"""What identifies a log's content between ingest and the stages that read it again.

``log_hash`` is the ingest marker's input hash (size and the first and last MiB of every file);
``log_fingerprint`` is recorded in ``ingest/metadata.json`` (``source_fingerprint``) and checked by
``verify_log_unchanged`` before the shard stage reads the colour and depth payloads from the log. A
content digest of the whole log computed during ingest's one read would make the check exact; this
module is its home.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from annotator.errors import LogError


def log_hash(log: Path) -> str:
    """Size and SHA-256 of the first and last MiB of every file of the log (a bag folder: sorted)."""
    p = Path(log)
    files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
    h = hashlib.sha256()
    for f in files:
        size = f.stat().st_size
        h.update(f"{f.relative_to(p) if p.is_dir() else f.name}:{size}\n".encode())
        with open(f, "rb") as fh:
            h.update(fh.read(1 << 20))
            if size > 2 << 20:
                fh.seek(size - (1 << 20))
                h.update(fh.read(1 << 20))
            elif size > 1 << 20:
                h.update(fh.read())
    return h.hexdigest()[:16]


def log_fingerprint(log: Path) -> dict[str, Any]:
    """What identifies the log's content for the stages that read it again after ingest (the shard stage
    reads the colour and depth payloads from it): its absolute path, each file's size and mtime, and
    ``log_hash`` (every message read back is also checked against its index row: stamp and size).
    Recorded in ``ingest/metadata.json`` (``source_fingerprint``); checked by
    ``verify_log_unchanged``. (A content digest of the whole log, computed during ingest's one read, would
    replace the mtime and the partial hash here: that is the place for it.)"""
    p = Path(log).resolve()
    files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
    return {
        "path": str(p),
        "files": [[str(f.relative_to(p)) if p.is_dir() else f.name, f.stat().st_size, f.stat().st_mtime_ns]
                  for f in files],
        "hash": log_hash(p),
    }


def verify_log_unchanged(log: Path, recorded: dict[str, Any] | None) -> None:
    """LogError (one line, naming the log) when ``log`` is gone or differs from its ingest fingerprint."""
    p = Path(log)
    if not p.exists():
        raise LogError(
            f"{p}: the log was moved or deleted since ingest; its colour and depth images are read from it "
            "(ingest indexes them) - put it back, or pass its new path to 'annotate run' or 'annotate ingest'"
        )
    if recorded is None:
        return
    try:
        now = log_fingerprint(p)
    except OSError as err:
        raise LogError(f"{p}: cannot be read since ingest ({err.strerror}); check it and its permissions") from err
    # the modification time is recorded but not compared: a copy (cp, rsync without -t) keeps the content
    sizes = [f[:2] for f in now["files"]]
    if sizes != [f[:2] for f in recorded.get("files", [])] or now["hash"] != recorded.get("hash"):
        raise LogError(
            f"{p}: the log changed since ingest (its size or content); its colour and depth images are read "
            "from it - put the original back, or rerun 'annotate ingest --force' and the later stages"
        )
