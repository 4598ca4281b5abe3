"""The small GraphCoT-VLA-style model (paper, Methods), sized to train on a CPU in minutes.

- ``GraphEncoder``: node features from the 3D positions (+ a node-type embedding), then two layers of
  H <- ReLU(G(LN(H), A)) with G the graph convolution D^-1/2 (A + I) D^-1/2 H W; one token per node.
- ``ImageEncoder``: a ViT-style patch embedding (a strided conv stem) shared by the cameras, plus
  learned patch-position and camera embeddings.
- ``Backbone``: a prefix-LM transformer over [image tokens, graph tokens, instruction tokens | CoT
  tokens]: the prefix attends bidirectionally, the CoT causally; ``cot_head`` predicts the next byte.
- ``ActionExpert``: a transformer over [state token, H noisy-action tokens] with a flow-time
  embedding, cross-attending to the backbone outputs (the prefix, plus the CoT unless it is dropped);
  it predicts the vector field v ~ eps - A for A^tau = tau A + (1 - tau) eps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from annotator.train.dataset import NUM_NODE_TYPES
from annotator.train.tokenizer import IGNORE, VOCAB_SIZE


@dataclass(frozen=True)
class ModelConfig:
    joints: int
    horizon: int
    cameras: int
    # (width, height) of the input images.
    image_size: tuple[int, int] = (64, 48)
    d_model: int = 64
    heads: int = 4
    backbone_layers: int = 2
    expert_layers: int = 2
    # Stem stride: each image becomes (w/patch) x (h/patch) tokens.
    patch: int = 16
    # Longest text (instruction + CoT) the backbone embeds positions for.
    max_text_tokens: int = 256
    vocab_size: int = VOCAB_SIZE
    # Ablations (``annotate train --ablate``): without the graph tokens (every node is padding), without
    # the CoT (its loss is never applied and inference never generates one).
    use_graph: bool = True
    use_cot: bool = True

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def normalized_adjacency(adj: Tensor, mask: Tensor) -> Tensor:
    """D^-1/2 (A + I) D^-1/2 over the real nodes (padding rows and columns are zero)."""
    m = mask.to(adj.dtype)
    a = adj * m[:, :, None] * m[:, None, :] + torch.diag_embed(m)
    deg = a.sum(-1).clamp(min=1.0)
    inv = deg.rsqrt()
    return inv[:, :, None] * a * inv[:, None, :]


class GraphConv(nn.Module):
    def __init__(self, d: int) -> None:
        super().__init__()
        self.weight = nn.Linear(d, d)

    def forward(self, h: Tensor, a_hat: Tensor) -> Tensor:
        return torch.bmm(a_hat, self.weight(h))


class GraphEncoder(nn.Module):
    """Two layers of LayerNorm -> graph convolution -> ReLU over 3D-position node features."""

    def __init__(self, d: int, layers: int = 2) -> None:
        super().__init__()
        self.pos = nn.Linear(3, d)
        self.type_emb = nn.Embedding(NUM_NODE_TYPES, d)
        self.norms = nn.ModuleList(nn.LayerNorm(d) for _ in range(layers))
        self.convs = nn.ModuleList(GraphConv(d) for _ in range(layers))

    def forward(self, node_pos: Tensor, node_type: Tensor, adj: Tensor, mask: Tensor) -> Tensor:
        a_hat = normalized_adjacency(adj, mask)
        h = self.pos(node_pos) + self.type_emb(node_type)
        for norm, conv in zip(self.norms, self.convs, strict=True):
            h = F.relu(conv(norm(h), a_hat))
        return h * mask[..., None].to(h.dtype)


class ImageEncoder(nn.Module):
    def __init__(self, d: int, cameras: int, image_size: tuple[int, int], patch: int) -> None:
        super().__init__()
        w, h = image_size
        if w % patch or h % patch or patch % 4:
            raise ValueError(f"image size {w}x{h} must be a multiple of the patch {patch} (a multiple of 4)")
        self.stem = nn.Sequential(nn.Conv2d(3, 32, 4, 4), nn.GELU(), nn.Conv2d(32, d, patch // 4, patch // 4))
        self.tokens_per_camera = (w // patch) * (h // patch)
        self.pos = nn.Parameter(torch.zeros(1, 1, self.tokens_per_camera, d))
        self.cam = nn.Parameter(torch.zeros(1, cameras, 1, d))
        nn.init.normal_(self.pos, std=0.02)
        nn.init.normal_(self.cam, std=0.02)

    def forward(self, images: Tensor) -> Tensor:
        """[B, C, 3, h, w] -> [B, C * tokens_per_camera, d]."""
        B, C = images.shape[:2]
        x = self.stem(images.flatten(0, 1) - 0.5)  # [B*C, d, gh, gw]
        x = x.flatten(2).transpose(1, 2).reshape(B, C, self.tokens_per_camera, -1)
        return (x + self.pos + self.cam).flatten(1, 2)


def sinusoidal(t: Tensor, d: int) -> Tensor:
    half = d // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=t.dtype, device=t.device) / half)
    ang = t[:, None] * freqs[None, :] * 2 * math.pi
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class ActionExpert(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.state_in = nn.Linear(cfg.joints, d)
        self.action_in = nn.Linear(cfg.joints, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.pos = nn.Parameter(torch.zeros(1, cfg.horizon + 1, d))
        nn.init.normal_(self.pos, std=0.02)
        layer = nn.TransformerDecoderLayer(
            d, cfg.heads, 4 * d, dropout=0.0, batch_first=True, norm_first=True
        )
        self.layers = nn.TransformerDecoder(layer, cfg.expert_layers)
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, cfg.joints)
        self.d = d

    def forward(
        self, noisy: Tensor, tau: Tensor, state: Tensor, memory: Tensor, memory_pad: Tensor
    ) -> Tensor:
        """The vector field v(A^tau, tau | obs): [B, H, J]."""
        t = self.time_mlp(sinusoidal(tau, self.d))[:, None, :]
        x = torch.cat([self.state_in(state)[:, None, :], self.action_in(noisy) + t], dim=1) + self.pos
        y = self.layers(x, memory, memory_key_padding_mask=memory_pad)
        return self.out(self.norm(y[:, 1:]))


@dataclass
class Prefix:
    """Backbone outputs needed by the heads."""

    hidden: Tensor  # [B, L, d]
    pad: Tensor  # [B, L] True = not a real token (key padding)
    cot_start: int  # first CoT position in the sequence


class GraphCoTModel(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.images = ImageEncoder(d, cfg.cameras, cfg.image_size, cfg.patch)
        self.graph = GraphEncoder(d)
        self.tok = nn.Embedding(cfg.vocab_size, d)
        self.text_pos = nn.Parameter(torch.zeros(1, cfg.max_text_tokens, d))
        self.segment = nn.Embedding(3, d)  # image, graph, text
        nn.init.normal_(self.text_pos, std=0.02)
        layer = nn.TransformerEncoderLayer(
            d, cfg.heads, 4 * d, dropout=0.0, batch_first=True, norm_first=True
        )
        self.backbone = nn.TransformerEncoder(layer, cfg.backbone_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.cot_head = nn.Linear(d, cfg.vocab_size)
        self.expert = ActionExpert(cfg)

    # -------------------------------------------------------------------------------- backbone
    def encode(self, batch: dict[str, Tensor], cot_in: Tensor | None) -> Prefix:
        """Run the prefix-LM over images, graph, instruction and (optionally) CoT input tokens."""
        img = self.images(batch["images"])
        tpc = self.images.tokens_per_camera
        img_pad = ~batch["image_mask"].repeat_interleave(tpc, dim=1)
        node_mask = batch["node_mask"] if self.cfg.use_graph else torch.zeros_like(batch["node_mask"])
        gr = self.graph(batch["node_pos"], batch["node_type"], batch["adj"], node_mask)
        prompt = batch["prompt"]
        text = prompt if cot_in is None else torch.cat([prompt, cot_in], dim=1)
        if text.shape[1] > self.cfg.max_text_tokens:
            text = text[:, : self.cfg.max_text_tokens]
        txt = self.tok(text) + self.text_pos[:, : text.shape[1]]
        seg = self.segment.weight
        x = torch.cat([img + seg[0], gr + seg[1], txt + seg[2]], dim=1)
        text_pad = text == 256  # PAD
        pad = torch.cat([img_pad, ~node_mask, text_pad], dim=1)
        n_prefix = img.shape[1] + gr.shape[1] + prompt.shape[1]
        L = x.shape[1]
        # prefix: bidirectional; CoT: causal over itself, sees the whole prefix
        allowed = torch.ones(L, L, dtype=torch.bool, device=x.device)
        if L > n_prefix:
            allowed[:n_prefix, n_prefix:] = False
            allowed[n_prefix:, n_prefix:] = torch.tril(
                torch.ones(L - n_prefix, L - n_prefix, dtype=torch.bool)
            )
        attn = torch.zeros(L, L, device=x.device).masked_fill(~allowed, float("-inf"))
        h = self.backbone(x, mask=attn, src_key_padding_mask=pad.float().masked_fill(pad, float("-inf")))
        return Prefix(self.norm(h), pad, n_prefix)

    def cot_logits(self, prefix: Prefix) -> Tensor:
        return self.cot_head(prefix.hidden[:, prefix.cot_start :])

    def velocity(self, noisy: Tensor, tau: Tensor, state: Tensor, prefix: Prefix, use_cot: Tensor) -> Tensor:
        """v(A^tau, tau) conditioned on the backbone outputs; ``use_cot`` [B] hides the CoT where False."""
        pad = prefix.pad.clone()
        pad[:, prefix.cot_start :] |= ~use_cot[:, None]
        return self.expert(noisy, tau, state, prefix.hidden, pad)

    # -------------------------------------------------------------------------------- training
    def losses(
        self,
        batch: dict[str, Tensor],
        drop: Tensor,
        tau: Tensor,
        noise: Tensor,
        lambda_cot: float = 1.0,
        lambda_action: float = 1.0,
    ) -> dict[str, Tensor]:
        """L = mean_b[(1 - d)(lambda_CoT L_CoT + lambda_action L_action) + d L_action].

        ``drop`` [B] is d ~ Bernoulli(p); the CoT head is evaluated only on the samples with d = 0, so
        with p = 1 it receives no gradient at all. L_CoT: mean cross-entropy over the CoT tokens (the
        instruction is input, never a target). L_action: flow matching, A^tau = tau A + (1 - tau) eps,
        target eps - A, mean over the non-padding steps.
        """
        A = batch["action"]
        if not self.cfg.use_cot:
            drop = torch.ones_like(drop)
        prefix = self.encode(batch, batch["cot_in"])
        noisy = tau[:, None, None] * A + (1 - tau[:, None, None]) * noise
        v = self.velocity(noisy, tau, batch["state"], prefix, ~drop)
        keep = (~batch["action_is_pad"]).to(v.dtype)[..., None]
        err = ((v - (noise - A)) ** 2 * keep).sum(dim=(1, 2))
        l_action = err / (keep.sum(dim=(1, 2)) * A.shape[-1]).clamp(min=1.0)
        l_cot = torch.zeros_like(l_action)
        applied = ~drop
        if applied.any():
            idx = applied.nonzero().squeeze(1)
            sub = Prefix(prefix.hidden[idx], prefix.pad[idx], prefix.cot_start)
            logits = self.cot_logits(sub)
            tgt = batch["cot_tgt"][idx]
            ce = F.cross_entropy(logits.transpose(1, 2), tgt, ignore_index=IGNORE, reduction="none")
            n = (tgt != IGNORE).sum(1).clamp(min=1)
            l_cot = l_cot.index_put((idx,), ce.sum(1) / n)
        d = drop.to(l_action.dtype)
        total = ((1 - d) * (lambda_cot * l_cot + lambda_action * l_action) + d * l_action).mean()
        return {
            "loss": total,
            "action": l_action.mean(),
            "cot": (l_cot * (1 - d)).sum() / (1 - d).sum().clamp(min=1),
            "cot_applied": (1 - d).mean(),
        }


def integrate_flow(velocity: Callable[[Tensor, Tensor], Tensor], noise: Tensor, steps: int) -> Tensor:
    """Euler-integrate dA/dtau = -v(A, tau) from tau = 0 (A = noise) to tau = 1 (the action chunk).

    With A^tau = tau A + (1 - tau) eps we have dA^tau/dtau = A - eps = -(eps - A) = -v.
    """
    x = noise
    dt = 1.0 / steps
    for k in range(steps):
        tau = torch.full((noise.shape[0],), k * dt, dtype=noise.dtype, device=noise.device)
        x = x - dt * velocity(x, tau)
    return x
