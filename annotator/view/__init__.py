"""``annotate view``: an episode of a work folder or a shard folder as a Rerun recording.

One command, the usual three destinations: spawn a viewer (with a bounded memory limit), connect to
a running one (``--connect URL``), or write an ``.rrd`` file (``--save FILE.rrd``) on a headless
machine. What is logged where: ``annotator.view.record`` (with ``future``, ``series``, ``timelines``); the data
logged: ``annotator.view.model``; the layout: ``annotator.view.layout``;
docs/view.md.
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from annotator.errors import AnnotatorError, WorkdirError

if TYPE_CHECKING:
    import rerun as rr

    from annotator.view.model import EpisodeView

APPLICATION_ID = "graphcot-annotator"
_MEMORY = re.compile(r"^\d+(\.\d+)?\s*(B|KB|MB|GB|TB|KiB|MiB|GiB|TiB|%)$", re.IGNORECASE)


class ViewError(AnnotatorError):
    """``annotate view`` was given an impossible combination of options or a missing episode."""


@dataclass(frozen=True)
class ViewOptions:
    # A work folder (view whatever stages exist for the episode) ...
    work: Path | None = None
    # ... or a shard folder (the --out of `annotate shard`); exactly one of the two.
    shards: Path | None = None
    # Episode id (work folder) or episode index (shards); optional when there is only one.
    episode: str | None = None
    # Write an .rrd file here instead of opening a viewer.
    save: Path | None = None
    # gRPC URL of a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    connect: str | None = None
    # Memory limit of a spawned viewer ("2GB", "75%"): it drops the oldest data beyond it.
    memory_limit: str = "2GB"

    def __post_init__(self) -> None:
        if (self.work is None) == (self.shards is None):
            raise ViewError("annotate view: give exactly one of --work W or --shards S")
        if self.save is not None and self.connect is not None:
            raise ViewError("annotate view: --save and --connect exclude each other; pick one destination")
        if self.save is not None and self.save.suffix != ".rrd":
            raise ViewError(f"{self.save}: --save needs a file name ending in .rrd")
        if not _MEMORY.match(self.memory_limit.strip()):
            raise ViewError(
                f"annotate view: --memory-limit '{self.memory_limit}' is not a size like 2GB, 512MB or 50%"
            )


def load_episode(opts: ViewOptions) -> EpisodeView:
    """The ``EpisodeView`` the options name."""
    if opts.work is not None:
        from annotator.view.workfolder import load_work_episode
        from annotator.workdir import Workdir

        work = Workdir(opts.work)
        cfg = work.load_pipeline()
        eps = work.episodes()
        if not eps:
            raise WorkdirError(
                f"{opts.work}: no ingested episodes; run 'annotate ingest LOG --pipeline P.toml "
                f"--work {opts.work}' first"
            )
        if opts.episode is None:
            if len(eps) > 1:
                raise ViewError(
                    f"{opts.work}: {len(eps)} episodes; pick one with --episode "
                    f"({', '.join(eps[:5])}{', ...' if len(eps) > 5 else ''})"
                )
            episode = eps[0]
        elif opts.episode in eps:
            episode = opts.episode
        else:
            raise ViewError(
                f"{opts.work}: episode '{opts.episode}' is not ingested (known: {', '.join(eps[:10])})"
            )
        return load_work_episode(work, episode, cfg)
    from annotator.view.shards import load_shard_episode

    assert opts.shards is not None
    return load_shard_episode(opts.shards, opts.episode)


VIEWER_PORT = 9876
# Seconds to wait for a viewer to take the whole episode before giving up.
FLUSH_TIMEOUT_S = 120.0


def _listening(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def spawn_viewer(memory_limit: str, port: int = VIEWER_PORT, wait_s: float = 10.0) -> str:
    """Start the venv's native ``rerun`` viewer on 127.0.0.1:``port`` with a memory limit (or reuse the
    one already listening there); returns the URL to connect to. Unlike ``rr.spawn`` the viewer's
    gRPC server binds the loopback interface only."""
    import shutil
    import subprocess
    import time

    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _listening(port):
        return url
    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.is_file() else shutil.which("rerun")
    if found is None:
        raise ViewError(
            "annotate view: the 'rerun' viewer executable is not installed (pip install rerun-sdk); "
            "or use --save FILE.rrd"
        )
    subprocess.Popen(
        [found, "--port", str(port), "--bind", "127.0.0.1", "--memory-limit", memory_limit],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if _listening(port):
            return url
        time.sleep(0.1)
    raise ViewError(
        f"annotate view: the Rerun viewer did not start listening on 127.0.0.1:{port} within "
        f"{wait_s:.0f} s; use --save FILE.rrd"
    )


def check_reachable(url: str, timeout_s: float = 3.0) -> None:
    """Refuse a --connect URL nothing listens at (the SDK would otherwise wait for it forever)."""
    import socket
    from urllib.parse import urlparse

    parsed = urlparse(url)
    if not parsed.scheme.startswith("rerun") or not parsed.hostname:
        raise ViewError(
            f"annotate view: --connect '{url}' is not a Rerun URL like rerun+http://127.0.0.1:9876/proxy"
        )
    port = parsed.port or (443 if parsed.scheme.endswith("https") else 9876)
    try:
        with socket.create_connection((parsed.hostname, port), timeout=timeout_s):
            pass
    except OSError as err:
        raise ViewError(
            f"annotate view: --connect '{url}': nothing listens at {parsed.hostname}:{port} ({err.strerror or err}); "
            "start a viewer with 'rerun' or use --save FILE.rrd"
        ) from err


def open_recording(ep: EpisodeView, opts: ViewOptions, save_to: Path | None = None) -> rr.RecordingStream:
    """A recording stream (recording id = the episode) connected to the chosen destination."""
    import rerun as rr

    from annotator.view.layout import blueprint

    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{ep.episode}")
    rec.set_log_time_enabled(False)  # no wall-clock timeline in the recording
    bp = blueprint(ep)
    if save_to is not None:
        rec.save(save_to, default_blueprint=bp)
    elif opts.connect is not None:
        check_reachable(opts.connect)
        try:
            rec.connect_grpc(opts.connect, default_blueprint=bp)
        except Exception as err:  # rerun raises plain exceptions for a malformed URL
            raise ViewError(
                f"annotate view: --connect '{opts.connect}': {err}; give the viewer's URL, e.g. "
                "rerun+http://127.0.0.1:9876/proxy"
            ) from err
    else:
        if sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        ):
            raise ViewError(
                "annotate view: no display to spawn a viewer on; use --save FILE.rrd (open it with "
                "'rerun FILE.rrd' elsewhere) or --connect URL"
            )
        rec.connect_grpc(spawn_viewer(opts.memory_limit), default_blueprint=bp)
    return rec


def view_episode(opts: ViewOptions) -> Path | None:
    """Log the episode to the destination the options name; returns the .rrd path when saving."""
    from annotator.view.record import record_episode

    if opts.connect is not None:
        check_reachable(opts.connect)  # before the (slow) loading
    ep = load_episode(opts)
    if opts.save is None:
        rec = open_recording(ep, opts)
        record_episode(rec, ep)
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)  # a viewer that went away must not hang the command
        return None
    final = opts.save
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    try:
        rec = open_recording(ep, opts, save_to=tmp)
        record_episode(rec, ep)
        rec.flush()
        rec.disconnect()  # closes the file sink (writes the footer)
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)
    return final
