"""The work folder: layout, atomic writes and per-stage completion markers.

```
W/pipeline.toml                          the pipeline TOML the work folder was made with (verbatim)
W/pipeline.json                          its source path, hash and resolved configuration
W/episodes/<episode>/<stage>/...         a stage's outputs for one episode
W/episodes/<episode>/<stage>/DONE.json   config hash, input hash, stats: written last
W/status/<episode>.<stage>.failed.json   the one-line reason of the latest failure
W/logs/<episode>.<stage>.log             what the stage printed for that episode
W/annotate.lock                          held (flock) by the command writing the folder: pid, host, command
```
A stage writes its whole output folder under a temporary name and renames it into place, so a
crash leaves either the previous complete output or nothing; the marker is written after the rename.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import socket
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from annotator.config import PipelineConfig, pipeline_from_dict
from annotator.errors import WorkdirError

STAGES = ("ingest", "align", "graph", "cot")
DONE = "DONE.json"
FAILED_SUFFIX = ".failed.json"  # W/status/<episode>.<stage>.failed.json
LOCK = "annotate.lock"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:  # a full disk, a signal: no temporary left behind
        tmp.unlink(missing_ok=True)
        raise


def dumps_json(obj: Any) -> bytes:
    """The one JSON encoding used for every file we write (sorted keys: byte-identical reruns)."""
    return (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, dumps_json(obj))


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise WorkdirError(f"{path}: missing") from err
    except json.JSONDecodeError as err:
        raise WorkdirError(f"{path}: not valid JSON ({err}); delete it and rerun the stage") from err


def file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


@contextlib.contextmanager
def atomic_dir(final: Path) -> Iterator[Path]:
    """Yield an empty temporary folder; when the block succeeds it replaces ``final``, and when it (or
    the replacing) fails it is removed. Usually a sibling, ``final`` replaced with two renames (a crash
    leaves the old folder or nothing). A ``final`` that is a mount point (a Docker volume) cannot be
    renamed: the temporary is made inside it, and its contents are replaced, entry by entry with renames
    (a crash leaves hidden ``.tmp-<pid>`` / ``.old-<pid>`` entries, removed by the next run)."""
    check_folder(final, "output folder")
    final.parent.mkdir(parents=True, exist_ok=True)
    mount = is_mount_point(final)
    where = final if mount else final.parent
    tmp = where / f".{final.name}.tmp-{os.getpid()}"
    old = where / f".{final.name}.old-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
        if mount:
            old.mkdir()
            for entry in sorted(final.iterdir()):
                if entry not in (tmp, old):
                    os.replace(entry, old / entry.name)
            for entry in sorted(tmp.iterdir()):
                os.replace(entry, final / entry.name)
            tmp.rmdir()
        else:
            if final.exists():
                os.replace(final, old)
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not mount and not final.exists():  # put the previous output back
            os.replace(old, final)
        raise
    shutil.rmtree(old, ignore_errors=True)


def is_mount_point(path: Path) -> bool:
    """Whether ``path`` is a mount point (another device, or, for a bind mount of a folder of the same
    filesystem, listed in /proc/self/mountinfo)."""
    if not path.is_dir():
        return False
    if os.path.ismount(path):
        return True
    try:
        lines = Path("/proc/self/mountinfo").read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return False
    real = os.path.realpath(path)
    for line in lines:
        fields = line.split()
        if len(fields) > 4:
            point = re.sub(r"\\([0-7]{3})", lambda m: chr(int(m.group(1), 8)), fields[4])
            if point == real:
                return True
    return False


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(folder: Path, prefix: str = ".") -> list[Path]:
    """Remove ``<prefix>*.tmp-<pid>`` / ``.old-<pid>`` entries of ``folder`` whose process is gone.

    A killed stage (or shard build) leaves its temporary folder behind; nothing ever reads it, and it
    can be as large as the output. Only processes of this machine can be checked: a live pid is kept.
    """
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        name = p.name
        if not name.startswith(prefix):
            continue
        for marker in (".tmp-", ".old-"):
            head, sep, tail = name.rpartition(marker)
            if sep and head and tail.isdigit() and not _pid_alive(int(tail)):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
                removed.append(p)
                break
    return removed

def _holder_text(raw: str) -> str:
    try:
        h = json.loads(raw)
        return f"pid {h['pid']} on {h['host']} ('{h['command']}', since {h['since']})"
    except (json.JSONDecodeError, KeyError, TypeError):
        return "another process (it has not written its name yet)"


def check_folder(path: Path, what: str) -> None:
    """A folder we are to write: ``WorkdirError`` (one line, what to do) when it is a file, a symlink
    loop, or under a file."""
    import errno

    p = Path(path)
    try:
        p.stat()
    except (FileNotFoundError, NotADirectoryError):
        parent = next((a for a in p.absolute().parents if a.exists() or a.is_symlink()), None)
        if parent is not None and not parent.is_dir():
            raise WorkdirError(f"{what} {path}: {parent} is a file, not a folder; pass a folder path") from None
        return
    except OSError as err:  # ELOOP, EACCES ...
        what_to_do = "fix or remove the link" if err.errno == errno.ELOOP else "pass a folder you can write"
        raise WorkdirError(f"{what} {path}: {err.strerror}; {what_to_do}") from None
    if not p.is_dir():
        raise WorkdirError(f"{what} {path}: is a file, not a folder; pass a folder (or remove the file)")


@dataclass(frozen=True)
class Workdir:
    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    # ----------------------------------------------------------------------------- layout
    @property
    def pipeline_toml(self) -> Path:
        return self.root / "pipeline.toml"

    @property
    def episodes_dir(self) -> Path:
        return self.root / "episodes"

    @property
    def logs_dir(self) -> Path:
        return self.root / "logs"

    @property
    def status_dir(self) -> Path:
        return self.root / "status"

    def episode_dir(self, episode: str) -> Path:
        return self.episodes_dir / episode

    def stage_dir(self, episode: str, stage: str) -> Path:
        return self.episodes_dir / episode / stage

    def episodes(self) -> list[str]:
        """Episodes with a complete ingest, sorted."""
        if not self.episodes_dir.is_dir():
            return []
        return sorted(p.name for p in self.episodes_dir.iterdir() if (p / "ingest" / DONE).is_file())

    # ----------------------------------------------------------------------------- the lock
    @property
    def lock_path(self) -> Path:
        return self.root / LOCK

    @contextlib.contextmanager
    def lock(self, command: str = "", wait_s: float = 0.0) -> Iterator[None]:
        """Hold the work folder's lock (``flock`` on ``W/annotate.lock``, released by the kernel when the
        process dies) for a command that writes the folder; the lock file names the holder. Another
        holder: wait up to ``wait_s`` seconds, then ``WorkdirError`` naming the lock and its holder."""
        import fcntl

        check_folder(self.root, "--work")
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            deadline = time.monotonic() + wait_s
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() >= deadline:
                        holder = os.pread(fd, 4096, 0).decode("utf-8", "replace")
                        raise WorkdirError(
                            f"{self.lock_path}: the work folder is in use by {_holder_text(holder)}; wait for it "
                            f"to finish, or use another --work"
                        ) from None
                    time.sleep(0.2)
            command = command or " ".join(["annotate", *sys.argv[1:]])
            info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": command,
                               "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
            os.ftruncate(fd, 0)
            os.pwrite(fd, (info + "\n").encode(), 0)
            try:
                yield
            finally:
                os.ftruncate(fd, 0)  # released: the file stays (removing it would race a waiter)
        finally:
            os.close(fd)

    # ----------------------------------------------------------------------------- pipeline
    def save_pipeline(self, cfg: PipelineConfig) -> None:
        """Record the pipeline this work folder is made with; refuse a different one."""
        text = cfg.source.read_text(encoding="utf-8")
        if self.pipeline_toml.is_file():
            old = read_json(self.root / "pipeline.json")
            if old.get("hash") == cfg.hash():
                return
        self.root.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(self.pipeline_toml, text.encode())
        atomic_write_json(
            self.root / "pipeline.json",
            {"source": str(cfg.source), "hash": cfg.hash(), "config": cfg.to_dict()},
        )

    def load_pipeline(self) -> PipelineConfig:
        """The pipeline recorded in the work folder (paths resolved against the original TOML)."""
        if not self.pipeline_toml.is_file():
            raise WorkdirError(
                f"{self.root}: not a work folder (no pipeline.toml); run 'annotate ingest LOG --pipeline P.toml "
                f"--work {self.root}' first"
            )
        meta = read_json(self.root / "pipeline.json")
        data = tomllib.loads(self.pipeline_toml.read_text(encoding="utf-8"))
        return pipeline_from_dict(data, Path(meta["source"]))

    # ----------------------------------------------------------------------------- stages
    @contextlib.contextmanager
    def stage_output(self, episode: str, stage: str) -> Iterator[Path]:
        """Yield a temporary folder; on success it replaces the stage's folder atomically."""
        with atomic_dir(self.stage_dir(episode, stage)) as tmp:
            yield tmp

    def mark_done(
        self, episode: str, stage: str, config_hash: str, input_hash: str, stats: dict[str, Any],
        source: dict[str, Any] | None = None,
    ) -> None:
        """Write the marker; ``source``: what the stage read from outside the work folder (ingest: the
        log's identity, ``annotator.sources.digest.LogIdentity``)."""
        rec = {"stage": stage, "episode": episode, "config_hash": config_hash, "input_hash": input_hash, "stats": stats}
        if source is not None:
            rec["source"] = source
        atomic_write_json(self.stage_dir(episode, stage) / DONE, rec)
        self.clear_failed(episode, stage)

    def failed_path(self, episode: str, stage: str) -> Path:
        """``W/status/<episode>.<stage>.failed.json``: the one-line reason of the stage's latest failure."""
        return self.status_dir / f"{episode}.{stage}{FAILED_SUFFIX}"

    def mark_failed(self, episode: str, stage: str, reason: str) -> None:
        atomic_write_json(self.failed_path(episode, stage), {"reason": reason})

    def clear_failed(self, episode: str, stage: str) -> None:
        self.failed_path(episode, stage).unlink(missing_ok=True)

    def log_path(self, episode: str, stage: str) -> Path:
        """``W/logs/<episode>.<stage>.log``: what the stage printed for that episode, then its result."""
        return self.logs_dir / f"{episode}.{stage}.log"

    def write_log(self, episode: str, stage: str, text: str) -> None:
        self.logs_dir.mkdir(parents=True, exist_ok=True)
        self.log_path(episode, stage).write_text(text, encoding="utf-8")

    def done_record(self, episode: str, stage: str) -> dict[str, Any] | None:
        path = self.stage_dir(episode, stage) / DONE
        if not path.is_file():
            return None
        rec = read_json(path)
        return rec if isinstance(rec, dict) else None

    def is_current(self, episode: str, stage: str, config_hash: str, input_hash: str) -> bool:
        rec = self.done_record(episode, stage)
        return bool(rec) and rec["config_hash"] == config_hash and rec["input_hash"] == input_hash  # type: ignore[index]

    def marker_hash(self, episode: str, stage: str) -> str:
        """The hash a downstream stage records as its input: the upstream marker's bytes."""
        path = self.require(episode, stage) / DONE
        return hashlib.sha256(path.read_bytes()).hexdigest()[:16]

    def require(self, episode: str, stage: str) -> Path:
        """The folder of a completed stage, or an error that names the command to run."""
        d = self.stage_dir(episode, stage)
        if not (d / DONE).is_file():
            raise WorkdirError(
                f"{self.root}: episode '{episode}' has no complete '{stage}' output; run "
                f"'annotate {stage} --work {self.root}' first"
            )
        return d
