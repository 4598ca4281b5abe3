"""Process lifetimes of ``annotate run``: pool workers die with their driver, signals stop a run cleanly.

- A pool worker (``worker_init``, the pool's initializer) ignores SIGINT (Ctrl-C reaches the whole
  process group; only the driver decides what happens), asks the kernel for SIGKILL when its parent
  dies (``prctl(PR_SET_PDEATHSIG)``, Linux), and runs a watchdog thread that exits the worker when its
  parent pid changes (the kernel's signal follows the parent *thread*, and other systems have none).
  So SIGKILL of the driver (the OOM killer, ``docker kill``) takes the workers down within a second.
- The driver turns SIGTERM (``docker stop``, a scheduler) into ``Stop`` while a run is in progress
  (``stop_on_signals``), and SIGINT into ``KeyboardInterrupt`` as Python does; the run then terminates
  its workers (``terminate_pool``) and records nothing as failed.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

# Seconds between the watchdog's looks at the parent pid.
WATCHDOG_S = 0.5
PR_SET_PDEATHSIG = 1


class Stop(BaseException):
    """SIGTERM (or SIGHUP) arrived while a run was in progress (a BaseException, like KeyboardInterrupt:
    no ``except Exception`` of a stage may swallow it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def set_parent_death_signal(sig: int = signal.SIGKILL) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux); False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def _watchdog(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(1)  # the driver is gone: nothing this worker does can be used any more
        time.sleep(WATCHDOG_S)


_in_task = False


def _on_term(signum: int, _frame: Any) -> None:
    if _in_task:
        raise Stop(signum)  # unwinds the stage: its temporary folder is removed on the way out
    os._exit(128 + signum)


def run_task(fn: Any, *args: Any) -> Any:
    """Run one pool task; SIGTERM during it unwinds it (cleaning up), then the worker exits."""
    global _in_task
    _in_task = True
    try:
        return fn(*args)
    except Stop as stop:
        os._exit(128 + stop.signum)
    finally:
        _in_task = False


def worker_init(parent: int) -> None:
    """The initializer of every pool worker: die with ``parent`` (the driver), leave SIGINT to it, and
    on SIGTERM (``terminate_pool``) stop the task in hand, cleaning up, then exit."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_term)
    set_parent_death_signal(signal.SIGKILL)
    if os.getppid() != parent:  # the driver died before the death signal was armed
        os._exit(1)
    threading.Thread(target=_watchdog, args=(parent,), name="parent-watchdog", daemon=True).start()


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """While the block runs (in the main thread): SIGTERM and SIGHUP raise ``Stop`` in it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: Any) -> None:
        raise Stop(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def terminate_pool(pool: Any, grace_s: float = 5.0) -> None:
    """Stop a ``ProcessPoolExecutor`` now: its workers get SIGTERM, then SIGKILL after ``grace_s``;
    queued work is dropped. (Python 3.14 has ``terminate_workers``; before, the pool's processes.)"""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            with contextlib.suppress(Exception):
                p.kill()
            p.join(1.0)
    pool.shutdown(wait=False, cancel_futures=True)
