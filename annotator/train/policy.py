"""Hybrid inference (paper, "Co-Training with Dropout"): the CoT is generated for the first frame
only (greedy, bounded length); every frame gets an action chunk from the flow, integrated with Euler
steps from tau = 0 (noise) to tau = 1; the first frame's chunk is conditioned on the generated CoT,
later ones skip reasoning (the CoT-dropped mode the model was co-trained for).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from annotator.errors import WorkdirError
from annotator.train.dataset import Normalizer, SampleTransform, collate, rows_from_table
from annotator.train.model import GraphCoTModel, ModelConfig, integrate_flow
from annotator.train.tokenizer import EOS, SEP, ByteTokenizer


@dataclass(frozen=True)
class PolicyStep:
    actions: np.ndarray  # [H, J] float32, joint units (de-normalised)
    cot: str | None  # the generated CoT (first frame only)


def observation_from_shard_row(
    row: dict[str, Any], cameras: tuple[str, ...], joints: int, horizon: int
) -> dict[str, Any]:
    """A shard row as returned by pyarrow's ``to_pylist`` -> the observation dict the policy takes."""
    import pyarrow as pa

    return rows_from_table(pa.Table.from_pylist([row]), cameras, joints, horizon)[0]


class GraphCoTPolicy:
    def __init__(
        self,
        model: GraphCoTModel,
        transform: SampleTransform,
        flow_steps: int = 10,
        max_cot_tokens: int = 160,
        seed: int = 0,
    ) -> None:
        self.model = model.eval()
        self.transform = transform
        self.flow_steps = flow_steps
        self.max_cot_tokens = max_cot_tokens
        self.tokenizer = ByteTokenizer()
        self.generator = torch.Generator().manual_seed(seed)
        self.cot: str | None = None
        self.cot_tokens: list[int] | None = None

    @classmethod
    def load(cls, checkpoint: Path, flow_steps: int = 10, seed: int = 0) -> GraphCoTPolicy:
        checkpoint = Path(checkpoint)
        if not checkpoint.is_file():
            raise WorkdirError(
                f"{checkpoint}: no checkpoint; run 'annotate train --shards S --out DIR' first"
            )
        ck = torch.load(io.BytesIO(checkpoint.read_bytes()), map_location="cpu", weights_only=True)
        mc = dict(ck["model_config"])
        mc["image_size"] = tuple(mc["image_size"])
        model = GraphCoTModel(ModelConfig(**mc))
        model.load_state_dict(ck["state_dict"])
        ds = ck["dataset"]
        transform = SampleTransform(
            tuple(ck["cameras"]),
            Normalizer.from_dict(ck["normalizer"]),
            tuple(ds["image_size"]),
            ds["max_prompt_tokens"],
            ds["max_cot_tokens"],
            {c: (int(v[0]), int(v[1])) for c, v in ck.get("source_sizes", {}).items()},
        )
        return cls(model, transform, flow_steps, ds["max_cot_tokens"], seed)

    def reset(self, seed: int | None = None) -> None:
        """A new episode: the next step generates the CoT again (and the flow noise restarts from ``seed``)."""
        self.cot = None
        self.cot_tokens = None
        if seed is not None:
            self.generator.manual_seed(seed)

    def regenerate_cot(self) -> None:
        """Generate the CoT again at the next step (hybrid inference: the subtask changed)."""
        self.cot_tokens = None

    @torch.no_grad()
    def generate_cot(self, batch: dict[str, torch.Tensor]) -> list[int]:
        """Greedy decoding, at most ``max_cot_tokens`` tokens (stops at EOS)."""
        tokens = [SEP]
        for _ in range(self.max_cot_tokens - 1):
            prefix = self.model.encode(batch, torch.tensor([tokens]))
            nxt = int(self.model.cot_logits(prefix)[0, -1].argmax())
            if nxt == EOS:
                break
            tokens.append(nxt)
        return tokens

    @torch.no_grad()
    def step(self, observation: dict[str, Any]) -> PolicyStep:
        """One control step: ``observation`` has state, images (encoded bytes per camera or None),
        node_pos / node_types / node_valid / edges and task (see ``observation_from_shard_row``)."""
        sample = self.transform({**observation, "cot_text": ""})
        batch = collate([sample])
        first = self.cot_tokens is None and self.model.cfg.use_cot
        if first:
            self.cot_tokens = self.generate_cot(batch)
            self.cot = self.tokenizer.decode(self.cot_tokens[1:])
        cot_in = torch.tensor([self.cot_tokens]) if first and self.cot_tokens is not None else None
        prefix = self.model.encode(batch, cot_in)
        use_cot = torch.tensor([first])
        cfg = self.model.cfg
        noise = torch.randn((1, cfg.horizon, cfg.joints), generator=self.generator)
        state = batch["state"]

        def field(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
            return self.model.velocity(x, tau, state, prefix, use_cot)

        a = integrate_flow(field, noise, self.flow_steps)[0].numpy()
        return PolicyStep(self.transform.normalizer.unaction(a), self.cot if first else None)
