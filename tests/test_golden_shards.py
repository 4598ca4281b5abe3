"""The shards of the sample episode are pinned byte for byte.

``annotate run`` on ``sample_data/episodes/*.mcap`` with ``pipelines/sim_food_preparation.toml``
must give exactly these files. The digests were recorded before the issue #12 refactor (moving
modules must not change one byte of output). If a deliberate change of the data moves them, record
the new digests here in the same commit and say why in its message.

The digests depend on the locked versions of pyarrow, numpy and opencv (Parquet encoding, JPEG
decoding): a lock-file upgrade that moves them is a data change too, and is reviewed as one.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

from conftest import ROOT

SAMPLE_DIGESTS = {
    "data/shard-00000.parquet": "bd036dd02446fbd75199a79e8ac67a0b3711445351228c6bbcb389c274ed7d72",
    "meta/episodes.jsonl": "624e32f942d91bc7b8f8e8f9ac194dde490aef0ec7e5e5e8dc90c52eee941e18",
    "meta/episodes_stats.jsonl": "57249aefa9e18a05dbd64fd0b10aa07a45ecb2690e8616bfaf53fe95960a2975",
    "meta/info.json": "186f17f6c6de8afa593cda40e131577b0c8bba5c97a60b4dd4ea8ccc35afe1e5",
    "meta/split.json": "1c2f6942d2dd495dea63d8fb203e56ecf8a83224806035f85a48c250db7d47aa",
    "meta/stats.json": "3c558179da6cbb39dcc3469e3c798bf12d4c0a99ebeb1ac3e47af3f0aeaba6e8",
}


def test_sample_episode_shards_are_byte_identical(tmp_path: Path) -> None:
    logs = sorted((ROOT / "sample_data" / "episodes").glob("*.mcap"))
    assert logs, "sample_data/episodes/*.mcap is missing"
    out = tmp_path / "shards"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    res = subprocess.run(
        [sys.executable, "-m", "annotator.cli", "run", *map(str, logs),
         "-p", str(ROOT / "pipelines" / "sim_food_preparation.toml"),
         "-w", str(tmp_path / "work"), "-o", str(out), "--workers", "1"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    got = {
        str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.rglob("*")) if p.is_file()
    }
    assert got == SAMPLE_DIGESTS
