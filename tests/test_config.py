"""The pipeline TOML loader: strict keys and types, errors that name file and key, CLI exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from annotator.config import load_pipeline
from annotator.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
FOOD = ROOT / "pipelines" / "sim_food_preparation.toml"


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = FOOD.read_text()
    assert old in text
    p = tmp_path / "p.toml"
    p.write_text(text.replace(old, new).replace("../sample_data", str(ROOT / "sample_data")))
    return p


@pytest.mark.parametrize("path", sorted((ROOT / "pipelines").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_pipelines_load(path: Path) -> None:
    cfg = load_pipeline(path)
    assert cfg.robot.urdf.is_file()
    assert len(cfg.robot.joints) == 16
    assert cfg.align.reference in cfg.cameras
    assert cfg.action_horizon == 30
    assert {t.label for t in cfg.cot.targets} <= set(cfg.graph.classes)


def test_defaults_and_hash_are_stable() -> None:
    a, b = load_pipeline(FOOD), load_pipeline(FOOD)
    assert a == b and a.hash() == b.hash()
    assert a.cot.delta_t == 30 and a.align.state == "interpolate"
    assert a.section_hash("align") != a.section_hash("graph")


def test_unknown_key_is_named(tmp_path: Path) -> None:
    p = _variant(tmp_path, "state_max_gap_ms = 20.0", "state_max_gap_ms = 20.0\nstate_max_gpa = 3")
    with pytest.raises(ConfigError, match=r"\[align\] state_max_gpa: unknown key \(did you mean 'state_max_gap_ms'\?\)"):
        load_pipeline(p)


def test_wrong_type_is_named(tmp_path: Path) -> None:
    p = _variant(tmp_path, "delta_t = 30", 'delta_t = "thirty"')
    with pytest.raises(ConfigError, match=r"\[cot\] delta_t: expected an integer, got 'thirty'"):
        load_pipeline(p)


def test_bad_choice_lists_the_choices(tmp_path: Path) -> None:
    p = _variant(tmp_path, 'state = "interpolate"', 'state = "linear"')
    with pytest.raises(ConfigError, match=r"\[align\] state: expected one of 'interpolate', 'previous', 'nearest'"):
        load_pipeline(p)


def test_nested_table_key_is_named(tmp_path: Path) -> None:
    p = _variant(tmp_path, 'frame = "head_camera_optical_frame"', 'frame = 3')
    with pytest.raises(ConfigError, match=r"\[cameras.head\] frame: expected a string"):
        load_pipeline(p)


def test_missing_required_key(tmp_path: Path) -> None:
    p = _variant(tmp_path, 'base_frame = "base_link"\n', "")
    with pytest.raises(ConfigError, match=r"\[robot\] base_frame: required key is missing"):
        load_pipeline(p)


def test_missing_file_and_missing_urdf(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="pipeline file not found"):
        load_pipeline(tmp_path / "nope.toml")
    p = tmp_path / "p.toml"
    p.write_text(FOOD.read_text())  # the relative URDF path no longer resolves from tmp_path
    with pytest.raises(ConfigError, match=r"\[robot\] urdf: file not found"):
        load_pipeline(p)


def test_not_toml(tmp_path: Path) -> None:
    p = tmp_path / "p.toml"
    p.write_text("[robot\nurdf = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_pipeline(p)


def test_cli_bad_config_exits_2_with_one_line(tmp_path: Path) -> None:
    p = _variant(tmp_path, "delta_t = 30", "delta_t = 30\nbogus = 1")
    log = tmp_path / "x.mcap"
    log.write_bytes(b"")
    res = subprocess.run(
        [sys.executable, "-m", "annotator.cli", "ingest", str(log), "--pipeline", str(p), "--work", str(tmp_path / "w")],
        capture_output=True, text=True, check=False,
    )
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "[cot] bogus: unknown key" in lines[0] and str(p) in lines[0]
    assert not (tmp_path / "w").exists()


def test_every_key_is_documented_in_the_pipelines_readme() -> None:
    """Each leaf key of every config section appears, as `key`, in pipelines/README.md."""
    import dataclasses

    from annotator import config as c

    text = (ROOT / "pipelines" / "README.md").read_text()
    sections = [c.RobotConfig, c.GripperConfig, c.CameraConfig, c.StreamsConfig, c.AlignConfig, c.GraphConfig,
                c.DetectorNoiseConfig, c.OpenAIConfig, c.CotConfig, c.ShardConfig]
    missing = []
    for cls in sections:
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(f.type) or f.name in ("noise", "openai"):
                continue
            if f"`{f.name}`" not in text:
                missing.append(f"{cls.__name__}.{f.name}")
    assert not missing, f"undocumented pipeline keys: {missing}"
