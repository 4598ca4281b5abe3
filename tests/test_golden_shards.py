"""The shards of the sample episode are pinned byte for byte.

``annotate run`` on ``sample_data/episodes/*.mcap`` with ``pipelines/sim_food_preparation.toml``
must give exactly these files. The digests were recorded from the shards written before the issue #12
refactor (moving modules must not change one byte of output). If a deliberate change of the data moves
them, record the new digests here in the same commit and say why in its message.

Moved deliberately by issue 16 (graph v2): the default ``[graph] temporal = "causal"`` fuses object nodes
over time (the graph's detections, hence the CoT and the shard's ``detections``/``cot.json`` columns), and
the new ``[graph]`` keys are in the configuration (``meta/info.json``). With ``temporal = "none"`` the
shard differs from the pre-issue-16 one only by float round-off in those two columns (<= 3.4e-14 m, the
compiled centroid kernel's order of sums) and the pipeline hash.

Three values in the shards depend on where the checkout lies (the log's and the URDF's absolute
paths in meta/, and the pipeline hash computed over them), so the digests are taken with those
values masked: the JSON files with the checkout's path and the pipeline hash replaced by
placeholders; each Parquet file over the bytes of every column chunk exactly as written (pages,
encodings, compression), its row-group layout, and its Arrow schema with all its metadata except the
pipeline hash. Every other byte is covered.

The digests depend on the locked versions of pyarrow, numpy and opencv (Parquet encoding, JPEG
decoding) and on ``annotator.__version__`` (in the metadata): an upgrade that moves them is a data
change too, and is reviewed as one.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
from conftest import ROOT

from annotator.shards.columns import PIPELINE_HASH_KEY

SAMPLE_DIGESTS = {
    "data/shard-00000.parquet": "36621187d5d9a2b09cef6b42a162f7296cc3581a9245076df25c4e37b6b95eb8",
    "meta/episodes.jsonl": "fd79ebcf646488e987e03689548a60b4d2594fd8c2d3ff50b05976ca9a8f4d22",
    "meta/episodes_stats.jsonl": "57249aefa9e18a05dbd64fd0b10aa07a45ecb2690e8616bfaf53fe95960a2975",
    # Re-recorded when #14's keys were added (info.json's copy of the pipeline gained depth_info,
    # depth_frame, plane_shape, support_z_m and grippers) and for issue 16 (the graph's temporal fusion,
    # the [graph] min_scores/nms_iou/temporal keys): see the module docstring.
    "meta/info.json": "9a0288e3de186ee2607afcae9ec3e5d190d5d7b0e114102c8e0c0766ee54e672",
    "meta/split.json": "1c2f6942d2dd495dea63d8fb203e56ecf8a83224806035f85a48c250db7d47aa",
    "meta/stats.json": "3c558179da6cbb39dcc3469e3c798bf12d4c0a99ebeb1ac3e47af3f0aeaba6e8",
}


def parquet_digest(path: Path) -> str:
    """Every column chunk's bytes as written, the row groups, and the Arrow schema less the pipeline hash."""
    h = hashlib.sha256()
    md = pq.read_metadata(path)
    data = path.read_bytes()
    for g in range(md.num_row_groups):
        rg = md.row_group(g)
        h.update(f"row group {g}: {rg.num_rows}\n".encode())
        for c in range(rg.num_columns):
            cc = rg.column(c)
            start = cc.dictionary_page_offset if cc.has_dictionary_page else cc.data_page_offset
            h.update(f"{cc.path_in_schema} {cc.compression} {cc.total_compressed_size}\n".encode())
            h.update(data[start : start + cc.total_compressed_size])
    schema = pq.read_schema(path)
    meta = {k: v for k, v in (schema.metadata or {}).items() if k != PIPELINE_HASH_KEY}
    h.update(schema.with_metadata(meta).serialize().to_pybytes())
    return h.hexdigest()


def shard_digests(out: Path, root: Path) -> dict[str, str]:
    pipeline_hash = json.loads((out / "meta" / "info.json").read_text())["pipeline"]["hash"]
    got = {}
    for p in sorted(out.rglob("*")):
        if not p.is_file():
            continue
        if p.suffix == ".parquet":
            assert pq.read_schema(p).metadata[PIPELINE_HASH_KEY] == pipeline_hash.encode()
            got[str(p.relative_to(out))] = parquet_digest(p)
        else:
            text = p.read_text().replace(str(root), "<ROOT>").replace(pipeline_hash, "<PIPELINE_HASH>")
            got[str(p.relative_to(out))] = hashlib.sha256(text.encode()).hexdigest()
    return got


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
    assert shard_digests(out, ROOT.resolve()) == SAMPLE_DIGESTS


def test_the_digest_sees_a_changed_byte(tmp_path: Path) -> None:
    """The masked digest still covers the data: one flipped byte in a column chunk changes it."""
    import pyarrow as pa

    path = tmp_path / "t.parquet"
    pq.write_table(pa.table({"x": list(range(100))}), path, compression="none")
    before = parquet_digest(path)
    cc = pq.read_metadata(path).row_group(0).column(0)
    raw = bytearray(path.read_bytes())
    start = cc.dictionary_page_offset if cc.has_dictionary_page else cc.data_page_offset
    raw[start + cc.total_compressed_size - 1] ^= 0xFF
    path.write_bytes(bytes(raw))
    assert parquet_digest(path) != before
