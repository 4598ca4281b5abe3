"""No stale reuse: a log whose content changed is never skipped as current.

The ingest marker records the log's identity (``annotator.sources.digest``): sizes and mtimes (the
fast path) and a content digest of every byte, computed from the bytes the reader reads anyway.
"""

from __future__ import annotations

import os
import random
import shutil
from collections.abc import Callable
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from conftest import pipeline_for

from annotator.config import load_pipeline
from annotator.errors import LogError
from annotator.sim.writers import open_log_writer
from annotator.sources import open_log
from annotator.sources.digest import BLOCK, FileDigest, LogDigest, content_digest
from annotator.stages.ingest import check_log, ingest_logs, recorded_source
from annotator.workdir import Workdir

PIPELINE = pipeline_for("food_preparation")
RGB = "/head/color/image_raw/compressed"


@pytest.fixture(scope="module")
def plain_log(sim_log: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The test log re-written with uncompressed chunks (a byte of a JPEG can be changed in place)."""
    dst = tmp_path_factory.mktemp("plain") / "plain.mcap"
    with open_log(sim_log()) as log, open_log_writer(dst, "mcap", compression="none") as out:
        for m in log.messages():
            out.write(m.topic, m.msgtype, m.log_time_ns, m.msg)
        for name, record in log.metadata().items():
            out.set_metadata(name, record)
    assert dst.stat().st_size > 3 << 20  # room for a change outside the first and last MiB
    return dst


def ingest(log: Path, work: Path) -> dict[str, object]:
    ((_ep, stats),) = list(ingest_logs([log], load_pipeline(PIPELINE), Workdir(work)))
    return stats


def _flip_a_jpeg_byte_in_the_middle(log: Path) -> int:
    """Change one byte of a JPEG payload between the first and the last MiB; size and the first/last
    MiB unchanged. Returns its offset."""
    raw = bytearray(log.read_bytes())
    at = raw.index(b"\xff\xd8\xff", len(raw) // 2) + 200
    assert 1 << 20 < at < len(raw) - (1 << 20)
    raw[at] ^= 0x55
    st = log.stat()
    log.write_bytes(bytes(raw))
    os.utime(log, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # a later mtime, as any write gives
    return at


def _jpegs(work: Path) -> list[bytes]:
    """Every colour payload of the episode as the later stages get it: ingest indexes the colour
    messages (#17) and they are read back from the log through that index."""
    import numpy as np

    from annotator.artifacts import payload_values

    cfg = load_pipeline(PIPELINE)
    ingest_dir = work / "episodes/ep/ingest"
    out: list[bytes] = []
    for f in sorted((ingest_dir / "streams").glob("*.rgb.parquet")):
        t = pq.read_table(f)
        out += payload_values(ingest_dir, cfg, f.name[: -len(".parquet")], t.column("data"), np.arange(len(t)))
    return out


def test_changed_middle_bytes_are_never_reused(plain_log: Path, tmp_path: Path) -> None:
    log = tmp_path / "ep.mcap"
    shutil.copy2(plain_log, log)
    work = tmp_path / "W"
    assert ingest(log, work)["skipped"] is False
    before = recorded_source(Workdir(work), "ep")
    assert before is not None and before.digest == content_digest(log)
    data_before = _jpegs(work)
    size = log.stat().st_size
    _flip_a_jpeg_byte_in_the_middle(log)
    assert log.stat().st_size == size
    with pytest.raises(LogError, match=r"ep.mcap: changed since it was ingested as episode 'ep'"):
        check_log(Workdir(work), "ep", log)
    assert ingest(log, work)["skipped"] is False  # re-read, not reused
    after = recorded_source(Workdir(work), "ep")
    assert after is not None and after.digest != before.digest
    data_after = _jpegs(work)
    assert sum(a != b for a, b in zip(data_before, data_after, strict=True)) == 1
    check_log(Workdir(work), "ep", log)
    assert ingest(log, work)["skipped"] is True


def test_the_same_bytes_with_a_new_mtime_are_reused_after_the_digest(plain_log: Path, tmp_path: Path) -> None:
    log = tmp_path / "ep.mcap"
    shutil.copy2(plain_log, log)
    work = tmp_path / "W"
    ingest(log, work)
    marker = (work / "episodes/ep/ingest/DONE.json").read_bytes()
    os.utime(log, ns=(1, 1_000_000_000))  # touched (a copy, a checkout): same content
    assert ingest(log, work)["skipped"] is True
    assert (work / "episodes/ep/ingest/DONE.json").read_bytes() == marker  # downstream stays current
    with open(log, "r+b") as fh:  # a size change is a change (no digest needed)
        fh.truncate(log.stat().st_size - 1)
    with pytest.raises(LogError):  # the cut MCAP is refused ...
        ingest(log, work)
    assert not recorded_source(Workdir(work), "ep").matches(log)  # ... and never taken as current


def test_the_digest_comes_from_the_readers_own_reads(plain_log: Path, sim_log: Callable[..., Path],
                                                     tmp_path: Path) -> None:
    """MCAP: nearly every byte is hashed as the reader reads it; the digest equals a full read's."""
    from annotator.episode_plan import EpisodePlan, episode_id
    from annotator.stages.ingest import ingest_one

    for log, share in ((plain_log, 0.9), (sim_log(), 0.7)):  # lost: a block at each chunk's end
        digest = LogDigest(log)
        ingest_one(EpisodePlan(log, episode_id(log)), load_pipeline(PIPELINE), Workdir(tmp_path / log.stem), digest)
        size = log.stat().st_size
        assert digest.bytes_fed >= share * size, (digest.bytes_fed, size)
        assert digest.hexdigest() == content_digest(log)


@pytest.mark.parametrize("fmt", ["rosbag1", "rosbag2"])
def test_bags_get_the_same_digest_as_a_full_read(fmt: str, sim_log: Callable[..., Path], tmp_path: Path) -> None:
    log = sim_log(fmt=fmt, seconds=1.0)
    work = tmp_path / "W"
    ((ep, _),) = list(ingest_logs([log], load_pipeline(PIPELINE), Workdir(work)))
    rec = recorded_source(Workdir(work), ep)
    assert rec is not None and rec.digest == content_digest(log)
    names = [f[0] for f in rec.files]
    assert (len(names) > 1) == (fmt == "rosbag2")  # a bag folder: every file of it


def test_block_digest_is_independent_of_the_read_order(tmp_path: Path) -> None:
    rng = random.Random(0)
    data = rng.randbytes(3 * BLOCK + 12345)
    f = tmp_path / "x.bin"
    f.write_bytes(data)
    want = FileDigest(f, len(data)).hexdigest()  # everything read at the end
    for trial in range(20):
        fd = FileDigest(f, len(data))
        pos = 0
        cuts = sorted(rng.sample(range(1, len(data)), 40))
        pieces = [(a, b) for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]
        rng.shuffle(pieces)
        for a, b in pieces[: len(pieces) - trial % 3]:  # some never read: filled in at the end
            fd.feed(a, data[a:b])
            if rng.random() < 0.3:  # overlapping re-reads
                fd.feed(max(0, a - 100), data[max(0, a - 100):b])
            pos += 1
        fd.feed(len(data) - 5, data[-5:] + b"beyond the end is ignored")
        assert fd.hexdigest() == want
    assert want != FileDigest(f, len(data) - 1).hexdigest()


def test_episodes_of_one_log_share_one_digest(plain_log: Path, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A split log or a LeRobot dataset is several episodes of one log: its content is hashed once, not
    once per episode (the digest is kept beside the work folder's markers while the log's stat holds)."""
    import annotator.stages.ingest as ingest_mod
    from annotator.episode_plan import EpisodePlan

    made: list[Path] = []

    class Counting(LogDigest):
        def __init__(self, log: Path) -> None:
            made.append(log)
            super().__init__(log)

    monkeypatch.setattr(ingest_mod, "LogDigest", Counting)
    work = Workdir(tmp_path / "W")
    plans = [EpisodePlan(plain_log, "first"), EpisodePlan(plain_log, "second")]
    list(ingest_logs(plans, load_pipeline(PIPELINE), work))
    assert made == [plain_log]
    a, b = recorded_source(work, "first"), recorded_source(work, "second")
    assert a is not None and a == b and a.digest == content_digest(plain_log)
