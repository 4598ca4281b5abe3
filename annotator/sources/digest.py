"""The identity of a log: a content digest of every byte, and its files' sizes and mtimes.

``content_digest(log)`` is SHA-256 over the log's files (a bag folder: every file, sorted by relative
name), each file hashed in 64 KiB blocks (``sha256(block)`` per block, then ``sha256`` over the size
and the block digests in order). Because every block is hashed on its own, the blocks can be hashed in
whatever order a reader happens to read them: ingest wraps the MCAP reader's file in a
``DigestingFile`` that hashes the bytes the reader reads anyway, and ``LogDigest.hexdigest()`` then
reads only the blocks no read covered (the summary's gaps, the rest of a split log's window, a bag
read by rosbags). The result is the same as ``content_digest`` over the file, whichever way it is got.

``LogIdentity`` is what the ingest marker records (``DONE.json`` ``"source"``): the digest, and per
file its size and mtime. Sizes and mtimes equal: the log is taken as unchanged without reading it
(the fast path, as make and rsync do); a size that differs: changed; the same sizes with another
mtime: the digest decides. ``check_unchanged`` is the check for any later stage that reads the log
again (``LogError`` naming the log when it changed since ingest).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from annotator.errors import LogError

BLOCK = 1 << 16
DIGEST_VERSION = "sha256-blocks-64KiB-v1"


def log_files(log: Path) -> list[tuple[str, Path]]:
    """``(name, path)`` of every file of a log: the file itself, or a folder's files sorted by relative name."""
    p = Path(log)
    if p.is_dir():
        return sorted((str(f.relative_to(p)), f) for f in p.rglob("*") if f.is_file())
    return [(p.name, p)]


class FileDigest:
    """Block digests of one file, fed in any order by ``feed(offset, data)``; ``hexdigest`` reads
    the blocks not yet covered."""

    def __init__(self, path: Path, size: int) -> None:
        self.path = Path(path)
        self.size = size
        self.nblocks = (size + BLOCK - 1) // BLOCK
        self.done: dict[int, bytes] = {}
        self.bytes_fed = 0  # bytes hashed from the reader's own reads (the rest is read at the end)

    def _block_len(self, i: int) -> int:
        return min(BLOCK, self.size - i * BLOCK)

    def feed(self, offset: int, data: bytes | bytearray | memoryview) -> None:
        """Hash the whole blocks inside ``data`` (read at ``offset``); the partly covered blocks at its
        edges are left to ``hexdigest`` (buffering them costs more than reading them again)."""
        n = len(data)
        if n < BLOCK or offset >= self.size:
            return
        view = memoryview(data)
        i = -(-offset // BLOCK)  # the first block that starts inside the read
        end = min(offset + n, self.size)
        while i < self.nblocks:
            lo = i * BLOCK
            hi = lo + self._block_len(i)
            if hi > end:
                break
            if i not in self.done:
                self.done[i] = hashlib.sha256(view[lo - offset : hi - offset]).digest()
                self.bytes_fed += hi - lo
            i += 1

    def hexdigest(self) -> str:
        missing = [i for i in range(self.nblocks) if i not in self.done]
        if missing:
            with open(self.path, "rb") as fh:
                for i in missing:
                    fh.seek(i * BLOCK)
                    self.done[i] = hashlib.sha256(fh.read(self._block_len(i))).digest()
        h = hashlib.sha256(f"{self.size}\n".encode())
        for i in range(self.nblocks):
            h.update(self.done[i])
        return h.hexdigest()


class LogDigest:
    """The content digest of a whole log, fed by its readers (``for_file``) while they read."""

    def __init__(self, log: Path) -> None:
        self.log = Path(log)
        self.identity = stat_identity(self.log)
        self.files = {path.resolve(): FileDigest(path, size)
                      for (_name, path), (_n, size, _m) in zip(log_files(self.log), self.identity, strict=True)}

    def for_file(self, path: Path) -> FileDigest | None:
        return self.files.get(Path(path).resolve())

    def hexdigest(self) -> str:
        h = hashlib.sha256(DIGEST_VERSION.encode())
        for (name, _size, _mtime), fd in zip(self.identity, self.files.values(), strict=True):
            h.update(f"\n{name}:{fd.hexdigest()}".encode())
        return h.hexdigest()

    @property
    def bytes_fed(self) -> int:
        return sum(fd.bytes_fed for fd in self.files.values())


class DigestingFile:
    """A binary file that feeds every byte read through it to a ``FileDigest`` (for readers that seek)."""

    def __init__(self, fh: IO[bytes], digest: FileDigest | None) -> None:
        self._fh = fh
        self._digest = digest

    def read(self, n: int = -1) -> bytes:
        if self._digest is None or 0 <= n < BLOCK:  # small reads (record headers): left to the end
            return self._fh.read(n)
        pos = self._fh.tell()
        data = self._fh.read(n)
        self._digest.feed(pos, data)
        return data

    def readline(self, limit: int = -1) -> bytes:
        return self._fh.readline(limit)  # a header line: left to the end

    def readinto(self, b: Any) -> int:
        pos = self._fh.tell()
        n = self._fh.readinto(b)  # type: ignore[attr-defined]
        if self._digest is not None and n:
            self._digest.feed(pos, memoryview(b)[:n])
        return int(n or 0)

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        return self._fh.seek(offset, whence)

    def tell(self) -> int:
        return self._fh.tell()

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return True

    def close(self) -> None:
        self._fh.close()

    @property
    def closed(self) -> bool:
        return self._fh.closed


def content_digest(log: Path) -> str:
    """The content digest of a log, read in full (what ingest records, got without a reader)."""
    return LogDigest(Path(log)).hexdigest()


Identity = tuple[tuple[str, int, int], ...]


def stat_identity(log: Path) -> Identity:
    """``(name, size, mtime_ns)`` of every file of the log."""
    out = []
    for name, path in log_files(Path(log)):
        st = path.stat()
        out.append((name, int(st.st_size), int(st.st_mtime_ns)))
    return tuple(out)


@dataclass(frozen=True)
class LogIdentity:
    digest: str
    files: Identity

    def to_json(self) -> dict[str, Any]:
        return {"digest": self.digest, "version": DIGEST_VERSION,
                "files": [{"name": n, "size": s, "mtime_ns": m} for n, s, m in self.files]}

    @classmethod
    def from_json(cls, d: Any) -> LogIdentity | None:
        if not isinstance(d, dict) or d.get("version") != DIGEST_VERSION or not isinstance(d.get("files"), list):
            return None
        return cls(str(d["digest"]), tuple((str(f["name"]), int(f["size"]), int(f["mtime_ns"])) for f in d["files"]))

    def matches(self, log: Path) -> bool:
        """Whether ``log`` still has this content: sizes and mtimes equal (fast path), else the digest
        (read in full only when the sizes are equal)."""
        now = stat_identity(log)
        if now == self.files:
            return True
        if [(n, s) for n, s, _ in now] != [(n, s) for n, s, _ in self.files]:
            return False
        return content_digest(log) == self.digest


def check_unchanged(log: Path, recorded: LogIdentity | None, episode: str) -> None:
    """``LogError`` unless ``log`` is the log ingest read for ``episode`` (for stages that read it again)."""
    if recorded is None:
        raise LogError(f"{log}: episode '{episode}' was ingested without a content digest; rerun 'annotate ingest'")
    try:
        same = recorded.matches(log)
    except OSError as err:
        raise LogError(f"{log}: cannot be read ({err.strerror}); it was ingested as episode '{episode}'") from err
    if not same:
        raise LogError(
            f"{log}: changed since it was ingested as episode '{episode}' (its content digest differs); "
            "rerun 'annotate ingest' (or 'annotate run') on it"
        )
