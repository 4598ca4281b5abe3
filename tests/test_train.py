"""The training module: dataset streaming, the paper's graph encoder and flow convention, co-training
with CoT dropout, and hybrid inference from a checkpoint written by ``annotate train``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from _synthetic import make_work
from torch.utils.data import DataLoader

from annotator.errors import WorkdirError
from annotator.shards.builder import build_shards
from annotator.train.dataset import DatasetOptions, ShardDataset, collate
from annotator.train.loop import TrainOptions, train_model
from annotator.train.model import (
    GraphCoTModel,
    GraphEncoder,
    ModelConfig,
    integrate_flow,
    normalized_adjacency,
)
from annotator.train.policy import GraphCoTPolicy, observation_from_shard_row

# Small enough for a CPU test: 32x24 images, 8x8 patches (12 tokens per camera), width 32.
FAST = {"d_model": 32, "image_size": (32, 24), "patch": 8, "batch_size": 8, "max_cot_tokens": 64}


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    s = make_work(tmp_path_factory.mktemp("synth"), n_episodes=4, frames=40, row_group_rows=8)
    out = tmp_path_factory.mktemp("shards") / "S"
    build_shards(s.work, s.cfg, s.episodes, out)
    return out


def _rows(shards: Path) -> list[dict[str, object]]:
    return pq.read_table(shards / "data" / "shard-00000.parquet").to_pylist()


def test_flow_integration_recovers_the_chunk_under_the_papers_convention() -> None:
    torch.manual_seed(0)
    A = torch.randn(2, 5, 3)

    # the exact field of A^tau = tau*A + (1 - tau)*eps with target eps - A, for a known A
    def v(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        return (x - A) / (1 - tau)[:, None, None]

    noise = torch.randn(2, 5, 3)
    torch.testing.assert_close(integrate_flow(v, noise, 10), A)
    # the opposite sign (integrating +v) does not reach the data
    assert not torch.allclose(integrate_flow(lambda x, t: -v(x, t), noise, 10), A, atol=0.1)


def test_graph_encoder_is_two_layers_of_norm_gcn_relu() -> None:
    torch.manual_seed(0)
    enc = GraphEncoder(8)
    assert len(enc.convs) == 2 and len(enc.norms) == 2
    pos = torch.randn(1, 4, 3)
    types = torch.tensor([[1, 2, 3, 3]])
    adj = torch.zeros(1, 4, 4)
    adj[0, 1, 2] = adj[0, 2, 1] = adj[0, 1, 3] = adj[0, 3, 1] = 1
    mask = torch.ones(1, 4, dtype=torch.bool)
    out = enc(pos, types, adj, mask)
    # by hand: H <- ReLU(D^-1/2 (A+I) D^-1/2 LN(H) W)
    a = adj[0] + torch.eye(4)
    dinv = a.sum(1).rsqrt()
    a_hat = dinv[:, None] * a * dinv[None, :]
    torch.testing.assert_close(normalized_adjacency(adj, mask)[0], a_hat)
    h = enc.pos(pos[0]) + enc.type_emb(types[0])
    for norm, conv in zip(enc.norms, enc.convs, strict=True):
        h = torch.relu(a_hat @ conv.weight(norm(h)))
    torch.testing.assert_close(out[0], h)
    # padding nodes change nothing for the real ones; node 0 (no edges) only sees itself
    pad_pos = torch.cat([pos, torch.randn(1, 2, 3)], 1)
    pad_types = torch.cat([types, torch.zeros(1, 2, dtype=torch.long)], 1)
    pad_adj = torch.zeros(1, 6, 6)
    pad_adj[:, :4, :4] = adj
    pad_adj[0, 0, 5] = pad_adj[0, 5, 0] = 1
    pad_mask = torch.tensor([[True] * 4 + [False] * 2])
    out2 = enc(pad_pos, pad_types, pad_adj, pad_mask)
    torch.testing.assert_close(out2[0, :4], out[0])
    assert torch.all(out2[0, 4:] == 0)


def test_dataset_streams_every_row_once_with_workers_and_normalises(shards: Path) -> None:
    ds0 = ShardDataset(shards, DatasetOptions(split="all", loop=False, shuffle_buffer=16))
    rows = _rows(shards)
    keys = sorted((int(r["episode_index"]), int(r["frame_index"])) for r in rows)  # type: ignore[call-overload]
    assert sorted((r["episode_index"], r["frame_index"]) for r in ds0.raw_rows()) == keys
    assert len(ds0.units) == 20  # 160 rows in row groups of 8
    ds2 = ShardDataset(shards, DatasetOptions(split="all", loop=False, shuffle_buffer=16))
    seen = []
    for batch_rows in DataLoader(_RawRows(ds2), batch_size=None, num_workers=2):
        seen.append(tuple(int(v) for v in batch_rows))
    assert sorted(seen) == keys
    # the split restricts the episodes; the transform normalises with stats.json
    train = ShardDataset(shards, DatasetOptions(split="train", loop=False))
    split = json.loads((shards / "meta" / "split.json").read_text())
    assert {r["episode_index"] for r in train.raw_rows()} == set(split["train"])
    stats = json.loads((shards / "meta" / "stats.json").read_text())
    first = rows[0]
    sample = train.transform(
        next(ShardDataset(shards, DatasetOptions(split="all", shuffle_buffer=0)).raw_rows())
    )
    mean, std = np.asarray(stats["observation.state"]["mean"]), np.asarray(stats["observation.state"]["std"])
    np.testing.assert_allclose(
        sample["state"].numpy() * std + mean, first["observation.state"], rtol=1e-5, atol=1e-6
    )
    assert sample["images"].shape == (3, 3, 48, 64) and sample["image_mask"].all()
    batch = collate([sample, train.transform(next(train.raw_rows()))])
    assert batch["adj"].shape[1] == batch["node_mask"].shape[1] and torch.equal(
        batch["adj"], batch["adj"].transpose(1, 2)
    )
    assert (batch["cot_tgt"][0, : len(str(first["cot.text"]))] >= 0).all()


class _RawRows(torch.utils.data.IterableDataset):  # type: ignore[type-arg]
    def __init__(self, ds: ShardDataset) -> None:
        self.ds = ds

    def __iter__(self):  # type: ignore[no-untyped-def]
        for r in self.ds.raw_rows():
            yield (r["episode_index"], r["frame_index"])


def test_missing_stats_names_the_command(shards: Path, tmp_path: Path) -> None:
    import shutil

    out = tmp_path / "S"
    shutil.copytree(shards, out)
    (out / "meta" / "stats.json").unlink()
    with pytest.raises(WorkdirError, match="annotate shard"):
        ShardDataset(out)


def test_cot_head_gets_no_gradient_when_every_sample_drops_it(shards: Path) -> None:
    ds = ShardDataset(shards, DatasetOptions(split="all", image_size=(32, 24)))
    it = iter(ds)
    batch = collate([next(it) for _ in range(4)])
    model = GraphCoTModel(
        ModelConfig(joints=6, horizon=8, cameras=3, image_size=(32, 24), d_model=32, patch=8)
    )
    out = model.losses(batch, torch.ones(4, dtype=torch.bool), torch.rand(4), torch.randn(4, 8, 6))
    out["loss"].backward()
    assert model.cot_head.weight.grad is None and float(out["cot_applied"]) == 0.0
    assert model.expert.out.weight.grad is not None
    model.zero_grad(set_to_none=True)
    out = model.losses(batch, torch.zeros(4, dtype=torch.bool), torch.rand(4), torch.randn(4, 8, 6))
    out["loss"].backward()
    assert model.cot_head.weight.grad is not None and float(out["cot"].detach()) > 0


def test_train_losses_fall_and_policy_infers(shards: Path, tmp_path: Path) -> None:
    res = train_model(
        TrainOptions(shards=shards, out=tmp_path / "run", steps=200, cot_dropout=0.5, seed=0, **FAST)
    )
    log = json.loads((tmp_path / "run" / "train_log.json").read_text())["steps"]
    assert len(log) == 200
    start_a = np.mean([s["action_loss"] for s in log[:5]])
    end_a = np.mean([s["action_loss"] for s in log[-25:]])
    start_c = np.mean([s["cot_loss"] for s in log[:5] if s["cot_loss"] is not None])
    end_c = np.mean([s["cot_loss"] for s in log[-25:] if s["cot_loss"] is not None])
    assert end_a < 0.4 * start_a, (start_a, end_a)
    assert end_c < 0.3 * start_c, (start_c, end_c)
    assert 0.2 < np.mean([s["cot_applied"] for s in log]) < 0.8
    assert "checkpoint" in res.render()

    policy = GraphCoTPolicy.load(tmp_path / "run" / "checkpoint.pt")
    rows = _rows(shards)
    obs = [observation_from_shard_row(r, policy.transform.cameras, 6, 8) for r in rows[:2]]
    first = policy.step(obs[0])
    assert first.actions.shape == (8, 6) and first.actions.dtype == np.float32
    assert isinstance(first.cot, str) and first.cot.startswith("I see")
    second = policy.step(obs[1])
    assert second.cot is None and second.actions.shape == (8, 6) and np.isfinite(second.actions).all()
    # the predicted chunk is in joint units and near the recorded one (a trained, not a random, model)
    err = np.abs(first.actions - np.asarray(rows[0]["action"])).mean()
    spread = np.asarray([r["action"] for r in rows]).std()
    assert err < spread, (err, spread)
    policy.reset()
    assert policy.step(obs[1]).cot is not None


def test_p1_never_applies_the_cot_loss(shards: Path, tmp_path: Path) -> None:
    train_model(TrainOptions(shards=shards, out=tmp_path / "p1", steps=15, cot_dropout=1.0, seed=1, **FAST))
    log = json.loads((tmp_path / "p1" / "train_log.json").read_text())["steps"]
    assert all(s["cot_applied"] == 0.0 and s["cot_loss"] is None for s in log)
    assert all(s["loss"] == pytest.approx(s["action_loss"]) for s in log)


def test_train_on_a_simulated_episode(staged_work, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from annotator.workdir import Workdir

    work = Workdir(staged_work("cot"))
    build_shards(work, work.load_pipeline(), work.episodes(), tmp_path / "S")
    train_model(
        TrainOptions(shards=tmp_path / "S", out=tmp_path / "run", steps=150, cot_dropout=0.5, seed=0, **FAST)
    )
    log = json.loads((tmp_path / "run" / "train_log.json").read_text())["steps"]
    start_a = np.mean([s["action_loss"] for s in log[:5]])
    end_a = np.mean([s["action_loss"] for s in log[-25:]])
    start_c = np.mean([s["cot_loss"] for s in log[:5] if s["cot_loss"] is not None])
    end_c = np.mean([s["cot_loss"] for s in log[-25:] if s["cot_loss"] is not None])
    assert end_a < 0.5 * start_a and end_c < 0.5 * start_c, (start_a, end_a, start_c, end_c)
    policy = GraphCoTPolicy.load(tmp_path / "run" / "checkpoint.pt")
    info = json.loads((tmp_path / "S" / "meta" / "info.json").read_text())
    J, H = len(info["robot"]["joints"]), info["action_horizon"]
    row = pq.read_table(tmp_path / "S" / "data" / "shard-00000.parquet").slice(0, 1).to_pylist()[0]
    step = policy.step(observation_from_shard_row(row, policy.transform.cameras, J, H))
    assert step.actions.shape == (H, J) and isinstance(step.cot, str)
