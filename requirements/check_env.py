"""Check the running venv against the lock: ``python requirements/check_env.py requirements/lock.txt``.

Fails (exit 2, one line per problem) when an installed distribution is not pinned in the lock or has
another version (a dependency added to pyproject.toml without ``make lock``, a venv left from older
installs), or when the CUDA build of torch or any nvidia-* package is installed. With ``--report``
it only lists how the venv differs from the lock (``make test-latest``) and exits 0.
The package itself (graphcot-annotator) and pip are not in the lock.
"""

from __future__ import annotations

import re
import sys
from importlib import metadata
from pathlib import Path

NOT_LOCKED = {"graphcot-annotator", "pip"}


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def read_lock(path: Path) -> dict[str, str]:
    pins = {}
    for raw in path.read_text().splitlines():
        line = raw.split("#", 1)[0].strip()
        if "==" in line:
            name, version = line.split("==", 1)
            pins[canonical(name.strip())] = version.strip()
    return pins


def installed() -> dict[str, str]:
    return {canonical(d.metadata["Name"]): d.version for d in metadata.distributions() if d.metadata["Name"]}


def problems(lock: dict[str, str], have: dict[str, str]) -> list[str]:
    out = []
    for name, version in sorted(have.items()):
        if name in NOT_LOCKED:
            continue
        if name.startswith("nvidia-"):
            out.append(f"{name}=={version} is installed: a CUDA build of torch came in (pin torch==2.13.0)")
        elif name == "torch" and "+cpu" not in version:
            out.append(f"torch=={version} is not the CPU build torch==2.13.0+cpu")
        elif name not in lock:
            out.append(f"{name}=={version} is installed but not in the lock")
        elif lock[name] != version:
            out.append(f"{name}=={version} is installed, the lock pins {lock[name]}")
    return out


def main(argv: list[str]) -> int:
    lock_path = Path(argv[0])
    report = "--report" in argv[1:]
    found = problems(read_lock(lock_path), installed())
    if report:
        print(
            f"{len(found)} distributions differ from {lock_path}:"
            if found
            else f"the venv equals {lock_path}"
        )
        for line in found:
            print(f"  {line}")
        return 0
    for line in found:
        print(f"error: {line}", file=sys.stderr)
    if found:
        print(
            f"error: this venv does not match {lock_path}: run 'make lock' after changing dependencies, "
            f"or remove the venv ({Path(sys.prefix)}) and install again",
            file=sys.stderr,
        )
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
