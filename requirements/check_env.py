"""Check the running venv against the lock: ``python requirements/check_env.py requirements/lock.txt [--extras dev,ray]``.

Fails (exit 2, one line per problem) when a distribution the package needs (with those extras, followed
through every dependency) is not pinned in the lock or has another version (a dependency added to
pyproject.toml without ``make lock``, a venv left from older installs), or when the CUDA build of torch
or any nvidia-* package is installed. Other tools a developer installed into the venv are left alone.
With ``--report`` it only lists the differences (``make test-latest``) and exits 0.
"""

from __future__ import annotations

import re
import sys
from importlib import metadata
from pathlib import Path

try:
    from packaging.requirements import Requirement
except ImportError:  # packaging comes with matplotlib; pip always vendors it
    from pip._vendor.packaging.requirements import Requirement  # type: ignore[no-redef]

PACKAGE = "graphcot-annotator"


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


def needed(root: str, extras: set[str]) -> set[str]:
    """The installed distributions ``root[extras]`` depends on, directly or not."""
    seen: set[str] = set()
    todo = [(canonical(root), extras)]
    while todo:
        name, wanted = todo.pop()
        try:
            requires = metadata.distribution(name).requires or []
        except metadata.PackageNotFoundError:
            continue
        for line in requires:
            req = Requirement(line)
            if req.marker is not None and not any(req.marker.evaluate({"extra": e}) for e in wanted or {""}):
                continue
            dep = canonical(req.name)
            if dep not in seen or req.extras:
                seen.add(dep)
                todo.append((dep, set(req.extras)))
    return seen


def problems(lock: dict[str, str], have: dict[str, str], need: set[str]) -> list[str]:
    out = []
    for name, version in sorted(have.items()):
        if name.startswith("nvidia-"):
            out.append(f"{name}=={version} is installed: a CUDA build of torch came in (pin torch==2.13.0)")
        elif name == "torch" and "+cpu" not in version:
            out.append(f"torch=={version} is not the CPU build torch==2.13.0+cpu")
        elif name not in need:
            continue
        elif name not in lock:
            out.append(f"{name}=={version} is installed but not in the lock")
        elif lock[name] != version:
            out.append(f"{name}=={version} is installed, the lock pins {lock[name]}")
    return out


def main(argv: list[str]) -> int:
    lock_path = Path(argv[0])
    report = "--report" in argv[1:]
    extras = set(argv[argv.index("--extras") + 1].split(",")) if "--extras" in argv else set()
    found = problems(read_lock(lock_path), installed(), needed(PACKAGE, extras))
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
