"""The lock file (requirements/lock.txt, `make lock`) and the venv check the Makefile runs after installing."""

from __future__ import annotations

import importlib.util
import tomllib
from types import ModuleType

from packaging.requirements import Requirement

from tests.conftest import ROOT

LOCK = ROOT / "requirements" / "lock.txt"


def check_env() -> ModuleType:
    spec = importlib.util.spec_from_file_location("check_env", ROOT / "requirements" / "check_env.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_lock_pins_the_cpu_torch_and_no_cuda() -> None:
    lock = check_env().read_lock(LOCK)
    assert lock["torch"] == "2.13.0+cpu"
    assert not [n for n in lock if n.startswith("nvidia-") or n == "triton"]
    assert "make lock" in LOCK.read_text().split("\n\n")[0]  # the header names the command that made it


def test_pyproject_ranges_admit_the_locked_versions() -> None:
    mod = check_env()
    lock = mod.read_lock(LOCK)
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    reqs = [Requirement(r) for r in [*project["dependencies"], *extras["dev"], *extras["ray"]]]
    missing = [r.name for r in reqs if mod.canonical(r.name) not in lock]
    assert not missing, f"not in the lock (run 'make lock'): {missing}"
    refused = [
        f"{r} vs {lock[mod.canonical(r.name)]}"
        for r in reqs
        if not r.specifier.contains(lock[mod.canonical(r.name)])
    ]
    assert not refused


def test_check_env_flags_what_the_lock_does_not_pin() -> None:
    mod = check_env()
    lock = {"numpy": "2.4.6", "torch": "2.13.0+cpu"}
    need = {"numpy", "torch", "av"}
    clean = {"numpy": "2.4.6", "torch": "2.13.0+cpu", "ipython": "9.0"}  # a developer's own tool: not ours
    assert mod.problems(lock, clean, need) == []
    bad = {"numpy": "2.5.0", "torch": "2.13.0", "av": "19.0.2", "nvidia-cublas": "13.1"}
    assert mod.problems(lock, bad, need) == [
        "av==19.0.2 is installed but not in the lock",
        "numpy==2.5.0 is installed, the lock pins 2.4.6",
        "nvidia-cublas==13.1 is installed: a CUDA build of torch came in (pin torch==2.13.0)",
        "torch==2.13.0 is not the CPU build torch==2.13.0+cpu",
    ]


def test_check_env_follows_the_package_through_its_extras() -> None:
    """The installed package's dependency closure, the extras adding theirs (what the check compares)."""
    mod = check_env()
    base, full = mod.needed(mod.PACKAGE, set()), mod.needed(mod.PACKAGE, {"dev", "ray"})
    assert {"numpy", "torch", "typer", "pytorch-kinematics", "matplotlib"} <= base  # matplotlib: transitive
    assert {"pytest", "ray", "pandas"} <= full - base  # pandas: through ray[data]
