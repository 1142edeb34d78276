"""PyTorch reference for visdyn's models and the golden parity fixtures.

The same architectures as the Rust crate ``visdyn-models`` (models/src/*.rs), written
as plain ``nn.Module``s whose ``state_dict`` keys are the Rust VarStore paths, so
weights move both ways. DINOv2 is Hugging Face ``transformers.Dinov2Model`` itself
(random weights), with the preprocessing of ``models/src/dinov2.rs``.

Usage (from the repository root, in ``source scripts/env.sh``)::

    python models/parity/gen_parity.py               # (re)write models/tests/fixtures/
    python models/parity/gen_parity.py --verify      # regenerate into a temp dir, compare
    python models/parity/gen_parity.py --check-rust DIR   # load checkpoints Rust saved, compare
    python models/parity/gen_parity.py --write-vits14 DIR # full ViT-S/14 weights + a 224 px case

Everything runs on the CPU in float32 from fixed seeds (deterministic).

Checkpoint format (shared with Rust, see docs/models.md): ``NAME.safetensors`` (the
state_dict) and ``NAME.json`` = ``{"format": "visdyn-models/checkpoint", "version": 1,
"kind": KIND, "config": {...}}``. An io file ``NAME_io.safetensors`` holds the test
cases as ``CASE/in/NAME`` and ``CASE/out/NAME`` tensors.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import tempfile
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

FORMAT = "visdyn-models/checkpoint"
VERSION = 1
ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "models" / "tests" / "fixtures"
#: Float32 parity tolerance (absolute, on outputs of order 1), as in the Rust tests.
TOLERANCE = 1e-4
LN_EPS = 1e-5
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Token types of the policy and the dynamics module (rows of ``type_embed``).
TYPE_IMAGE, TYPE_PROJECTILE, TYPE_GATE, TYPE_ACTION = 0, 1, 2, 3
NUM_TOKEN_TYPES = 4

VARIANTS = {
    # variant: (image frames in the policy's input, privileged/predicted tokens used)
    "full": ("one", True),
    "b1_current_image": ("one", False),
    "b2_image_history": ("history", False),
    "b3_no_image": ("none", True),
}


# -- default configs (the same values as the Rust ``Default`` impls) ---------------------
def patch_encoder_config(**kw) -> dict:
    c = {"image_height": 64, "image_width": 64, "patch_size": 8, "stem_channels": 32, "dim": 64}
    c.update(kw)
    return c


def privileged_config(**kw) -> dict:
    c = {"p_max": 3, "row_features": 9, "hidden": 64, "token_dim": 64}
    c.update(kw)
    return c


def policy_config(**kw) -> dict:
    c = {
        "variant": "full",
        "history_frames": 4,
        "image_dim": 64,
        "d_model": 64,
        "num_layers": 2,
        "num_heads": 4,
        "mlp_ratio": 4,
        "action_dim": 3,
        "log_std_init": -0.5,
        "privileged": privileged_config(),
    }
    c.update(kw)
    return c


def dynamics_config(**kw) -> dict:
    c = {
        "history_frames": 4,
        "image_dim": 64,
        "d_model": 64,
        "num_encoder_layers": 2,
        "num_decoder_layers": 2,
        "num_heads": 4,
        "mlp_ratio": 4,
        "action_dim": 3,
        "p_max": 3,
        "token_dim": 64,
        "ordering": "matched",
        "presence_weight": 1.0,
    }
    c.update(kw)
    return c


def dinov2_config(**kw) -> dict:
    """ViT-S/14 as published (facebook/dinov2-small): 518 px grid, 224 px input."""
    c = {
        "hidden_size": 384,
        "num_hidden_layers": 12,
        "num_attention_heads": 6,
        "mlp_ratio": 4,
        "patch_size": 14,
        "pretrained_image_size": 518,
        "image_size": 224,
        "layer_norm_eps": 1e-6,
        "token_pool": 1,
    }
    c.update(kw)
    return c


def vit_dino_config(**kw) -> dict:
    """The ViT pretrained here (train/configs/encoder_dino.toml, models/shipped/encoder):
    DINOv2's architecture at 64 px, patch 8 (an 8 x 8 grid)."""
    c = dinov2_config(
        hidden_size=96,
        num_hidden_layers=4,
        num_attention_heads=3,
        patch_size=8,
        pretrained_image_size=64,
        image_size=64,
    )
    c.update(kw)
    return c


# -- building blocks (models/src/layers.rs) ----------------------------------------------
class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, out: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim if out is None else out)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


def _attend(q, k, v, mask):
    # q (b, h, tq, hd), k/v (b, h, tk, hd); mask (b, tk) bool, True = attend
    attn_mask = None if mask is None else mask[:, None, None, :]
    return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)


class SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, mask=None):
        b, t, d = x.shape
        qkv = self.qkv(x).reshape(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        o = _attend(qkv[0], qkv[1], qkv[2], mask)  # (b, h, t, hd)
        return self.proj(o.transpose(1, 2).reshape(b, t, d))


class CrossAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, memory, mask=None):
        b, t, d = x.shape
        s = memory.shape[1]
        hd = d // self.heads
        q = self.q(x).reshape(b, t, self.heads, hd).transpose(1, 2)
        kv = self.kv(memory).reshape(b, s, 2, self.heads, hd).permute(2, 0, 3, 1, 4)
        o = _attend(q, kv[0], kv[1], mask)
        return self.proj(o.transpose(1, 2).reshape(b, t, d))


class Block(nn.Module):
    """Pre-LN transformer encoder block."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = SelfAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, dim * mlp_ratio)

    def forward(self, x, mask=None):
        x = x + self.attn(self.norm1(x), mask)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """Pre-LN DETR-style decoder block: query self-attention, cross-attention, MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.self_attn = SelfAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.cross_attn = CrossAttention(dim, heads)
        self.norm3 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, dim * mlp_ratio)

    def forward(self, x, memory, memory_mask=None):
        x = x + self.self_attn(self.norm1(x))
        x = x + self.cross_attn(self.norm2(x), memory, memory_mask)
        return x + self.mlp(self.norm3(x))


# -- the models --------------------------------------------------------------------------
class PatchEncoder(nn.Module):
    """models/src/patch_encoder.rs: conv stem -> (batch, tokens, dim)."""

    def __init__(self, c: dict):
        super().__init__()
        p = c["patch_size"]
        self.conv1 = nn.Conv2d(3, c["stem_channels"], 3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(c["stem_channels"], c["dim"], p // 2, stride=p // 2)
        n = (c["image_height"] // p) * (c["image_width"] // p)
        self.pos_embed = nn.Parameter(torch.randn(1, n, c["dim"]) * 0.02)
        self.norm = nn.LayerNorm(c["dim"], eps=LN_EPS)

    def forward(self, images):  # (b, 3, h, w) in [0, 1]
        x = imagenet_normalize(images)
        x = self.conv2(F.gelu(self.conv1(x)))  # (b, dim, h/p, w/p)
        x = x.flatten(2).transpose(1, 2) + self.pos_embed
        return self.norm(x)  # (b, tokens, dim)


class PrivilegedEncoder(nn.Module):
    """models/src/privileged.rs: one shared MLP per row (projectiles and gate)."""

    def __init__(self, c: dict):
        super().__init__()
        self.mlp = Mlp(c["row_features"], c["hidden"], c["token_dim"])

    def forward(self, features):  # (b, p_max + 1, row_features)
        return self.mlp(features)  # (b, p_max + 1, token_dim)


def _type_rows(p_max: int) -> torch.Tensor:
    return torch.tensor([TYPE_PROJECTILE] * p_max + [TYPE_GATE])


class Policy(nn.Module):
    """models/src/policy.rs."""

    def __init__(self, c: dict):
        super().__init__()
        self.c = c
        frames_kind, uses_priv = VARIANTS[c["variant"]]
        self.frames = {"one": 1, "history": c["history_frames"], "none": 0}[frames_kind]
        self.uses_privileged = uses_priv
        d = c["d_model"]
        self.readout_token = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.type_embed = nn.Embedding(NUM_TOKEN_TYPES, d)
        if self.frames > 0:
            self.image_proj = nn.Linear(c["image_dim"], d)
            self.frame_embed = nn.Embedding(self.frames, d)
        if uses_priv:
            self.privileged = PrivilegedEncoder(c["privileged"])
        self.action_proj = nn.Linear(c["action_dim"], d)
        self.blocks = nn.ModuleList(
            [Block(d, c["num_heads"], c["mlp_ratio"]) for _ in range(c["num_layers"])]
        )
        self.norm = nn.LayerNorm(d, eps=LN_EPS)
        self.actor_mean = nn.Linear(d, c["action_dim"])
        self.critic = nn.Linear(d, 1)
        self.log_std = nn.Parameter(torch.full((c["action_dim"],), float(c["log_std_init"])))

    def forward(self, prev_action, image_tokens=None, tokens=None, mask=None):
        """image_tokens (b, frames, n, image_dim); tokens (b, p+1, d) privileged or
        predicted; mask (b, p+1) float, 1 = present; prev_action (b, action_dim)."""
        b = prev_action.shape[0]
        te = self.type_embed.weight
        parts = [self.readout_token.expand(b, -1, -1)]
        keep = [torch.ones(b, 1, dtype=torch.bool)]
        if self.frames > 0:
            f, n = image_tokens.shape[1], image_tokens.shape[2]
            x = self.image_proj(image_tokens) + self.frame_embed.weight[:, None, :]
            x = x + te[TYPE_IMAGE]
            parts.append(x.reshape(b, f * n, -1))
            keep.append(torch.ones(b, f * n, dtype=torch.bool))
        if self.uses_privileged:
            p1 = tokens.shape[1]
            parts.append(tokens + te[_type_rows(p1 - 1)])
            keep.append(mask > 0.5)
        parts.append((self.action_proj(prev_action) + te[TYPE_ACTION])[:, None, :])
        keep.append(torch.ones(b, 1, dtype=torch.bool))
        x = torch.cat(parts, 1)  # (b, tokens, d)
        key_mask = torch.cat(keep, 1) if self.uses_privileged else None
        for blk in self.blocks:
            x = blk(x, key_mask)
        h = self.norm(x[:, 0])  # (b, d)
        mean = self.actor_mean(h)
        return mean, self.log_std.expand_as(mean), self.critic(h)[:, 0]


class Dynamics(nn.Module):
    """models/src/dynamics.rs: DETR-style encoder-decoder over the last N pairs."""

    def __init__(self, c: dict):
        super().__init__()
        self.c = c
        d = c["d_model"]
        h, r = c["num_heads"], c["mlp_ratio"]
        self.image_proj = nn.Linear(c["image_dim"], d)
        self.action_proj = nn.Linear(c["action_dim"], d)
        self.frame_embed = nn.Embedding(c["history_frames"], d)
        self.type_embed = nn.Embedding(NUM_TOKEN_TYPES, d)
        self.encoder = nn.ModuleList([Block(d, h, r) for _ in range(c["num_encoder_layers"])])
        self.encoder_norm = nn.LayerNorm(d, eps=LN_EPS)
        self.query_embed = nn.Embedding(c["p_max"] + 1, d)
        self.decoder = nn.ModuleList(
            [DecoderBlock(d, h, r) for _ in range(c["num_decoder_layers"])]
        )
        self.decoder_norm = nn.LayerNorm(d, eps=LN_EPS)
        self.token_head = nn.Linear(d, c["token_dim"])
        self.presence_head = nn.Linear(d, 1)

    def forward(self, image_tokens, actions, history_mask=None):
        """image_tokens (b, n_frames, n, image_dim), actions (b, n_frames, action_dim),
        history_mask (b, n_frames) float, 1 = valid frame (None: all valid)."""
        b, f, n, _ = image_tokens.shape
        te = self.type_embed.weight
        fe = self.frame_embed.weight[:, None, :]  # (f, 1, d)
        img = self.image_proj(image_tokens) + fe + te[TYPE_IMAGE]  # (b, f, n, d)
        act = self.action_proj(actions)[:, :, None, :] + fe + te[TYPE_ACTION]  # (b, f, 1, d)
        memory = torch.cat([img, act], 2).reshape(b, f * (n + 1), -1)
        mem_mask = None
        if history_mask is not None:
            mem_mask = (history_mask > 0.5)[:, :, None].expand(b, f, n + 1).reshape(b, -1)
        for blk in self.encoder:
            memory = blk(memory, mem_mask)
        memory = self.encoder_norm(memory)
        x = self.query_embed.weight[None].expand(b, -1, -1)
        for blk in self.decoder:
            x = blk(x, memory, mem_mask)
        x = self.decoder_norm(x)  # (b, p_max + 1, d)
        tokens = self.token_head(x)
        logits = self.presence_head(x[:, :-1])[..., 0]  # (b, p_max)
        mask = torch.cat([(logits > 0).float(), torch.ones(b, 1)], 1)
        return tokens, logits, mask


def permutation_matrices(p: int) -> torch.Tensor:
    """(p!, p, p) one-hot: [k, i, j] = 1 when permutation k sends query i to slot j."""
    perms = list(itertools.permutations(range(p)))
    m = torch.zeros(len(perms), p, p)
    for k, perm in enumerate(perms):
        for i, j in enumerate(perm):
            m[k, i, j] = 1.0
    return m


def dynamics_loss(c, tokens, logits, target_tokens, target_mask):
    """Mean over the batch of: gate-token MSE + (1/P) * sum over projectile queries of
    (present * token MSE + presence_weight * BCE), with queries assigned to target slots
    in canonical order (nearest first) or by the best permutation ("matched")."""
    p = c["p_max"]
    gate = ((tokens[:, p] - target_tokens[:, p]) ** 2).mean(-1)  # (b,)
    pred, tgt = tokens[:, :p], target_tokens[:, :p]
    present = target_mask[:, :p]  # (b, p)
    mse = ((pred[:, :, None, :] - tgt[:, None, :, :]) ** 2).mean(-1)  # (b, i, j)
    lg = logits[:, :, None].expand(-1, p, p)
    pr = present[:, None, :].expand(-1, p, p)
    bce = F.binary_cross_entropy_with_logits(lg, pr, reduction="none")
    cost = pr * mse + c["presence_weight"] * bce  # (b, query i, slot j)
    if c["ordering"] == "canonical":
        per_sample = torch.diagonal(cost, dim1=1, dim2=2).sum(-1)
    else:
        perms = permutation_matrices(p)  # (k, p, p)
        per_sample = (cost[:, None] * perms[None]).sum((2, 3)).min(1).values
    return (gate + per_sample / p).mean()


# -- DINOv2 (Hugging Face) ---------------------------------------------------------------
def imagenet_normalize(images):
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (images - mean) / std


def dinov2_preprocess(c: dict, images):
    """(b, 3, h, w) in [0, 1] -> (b, 3, s, s) normalized, s = image_size."""
    s = c["image_size"]
    if images.shape[2] != s or images.shape[3] != s:
        images = F.interpolate(
            images, size=(s, s), mode="bicubic", align_corners=False, antialias=True
        )
    return imagenet_normalize(images)


def hf_dinov2(c: dict):
    from transformers import Dinov2Config, Dinov2Model

    cfg = Dinov2Config(
        hidden_size=c["hidden_size"],
        num_hidden_layers=c["num_hidden_layers"],
        num_attention_heads=c["num_attention_heads"],
        mlp_ratio=c["mlp_ratio"],
        patch_size=c["patch_size"],
        image_size=c["pretrained_image_size"],
        layer_norm_eps=c["layer_norm_eps"],
    )
    return Dinov2Model(cfg).eval()


def dinov2_patch_tokens(c: dict, model, images):
    x = model(pixel_values=dinov2_preprocess(c, images)).last_hidden_state[:, 1:]
    k = c["token_pool"]
    if k > 1:
        b, n, d = x.shape
        g = c["image_size"] // c["patch_size"]
        x = x.transpose(1, 2).reshape(b, d, g, g)
        x = F.avg_pool2d(x, k).flatten(2).transpose(1, 2)
    return x  # (b, tokens, hidden)


def hf_to_legacy_names(sd: dict) -> dict:
    """transformers 5 names -> the names in the HF hub's facebook/dinov2-* files."""
    out = {}
    for k, v in sd.items():
        k = k.replace("attention.q_proj", "attention.attention.query")
        k = k.replace("attention.k_proj", "attention.attention.key")
        k = k.replace("attention.v_proj", "attention.attention.value")
        k = k.replace("attention.o_proj", "attention.output.dense")
        out["dinov2." + k] = v
    return out


def hf_to_hub_names(sd: dict, layers: int) -> dict:
    """transformers 5 names -> the torch hub (facebookresearch/dinov2) names."""
    out = {
        "cls_token": sd["embeddings.cls_token"],
        "mask_token": sd["embeddings.mask_token"],
        "pos_embed": sd["embeddings.position_embeddings"],
        "patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
        "patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
        "norm.weight": sd["layernorm.weight"],
        "norm.bias": sd["layernorm.bias"],
    }
    for i in range(layers):
        a, b = f"encoder.layer.{i}.", f"blocks.{i}."
        for w in ("weight", "bias"):
            out[b + f"attn.qkv.{w}"] = torch.cat(
                [sd[a + f"attention.{n}_proj.{w}"] for n in "qkv"], 0
            )
            out[b + f"attn.proj.{w}"] = sd[a + f"attention.o_proj.{w}"]
            for n in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                out[b + f"{n}.{w}"] = sd[a + f"{n}.{w}"]
        out[b + "ls1.gamma"] = sd[a + "layer_scale1.lambda1"]
        out[b + "ls2.gamma"] = sd[a + "layer_scale2.lambda1"]
    return out


# -- io ----------------------------------------------------------------------------------
def checkpoint_json(kind: str, config: dict) -> dict:
    return {"format": FORMAT, "version": VERSION, "kind": kind, "config": config}


def save_checkpoint(out: Path, name: str, kind: str, config: dict, module: nn.Module):
    sd = {k: v.detach().contiguous() for k, v in module.state_dict().items()}
    save_file(sd, str(out / f"{name}.safetensors"))
    text = json.dumps(checkpoint_json(kind, config), indent=2, sort_keys=True) + "\n"
    (out / f"{name}.json").write_text(text)


def randomize_(module: nn.Module, gen: torch.Generator, scale: float = 0.3):
    """Every parameter random (so each one matters in the parity check); LayerNorm and
    LayerScale weights near 1."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            is_norm = p.dim() == 1 and "norm" in name and name.endswith("weight")
            if name.endswith("lambda1") or is_norm:
                p.copy_(1.0 + torch.randn(p.shape, generator=gen) * scale)
            elif p.dim() >= 2 and name.endswith("weight"):
                fan_in = math.prod(p.shape[1:])
                p.copy_(torch.randn(p.shape, generator=gen) / math.sqrt(fan_in))
            else:
                p.copy_(torch.randn(p.shape, generator=gen) * scale)


def privileged_inputs(gen, b: int, p_max: int, width: int):
    """Rows in the simulator's layout (docs/sim.md): P_max projectiles nearest first,
    then the gate; absent projectile rows are zero with mask 0."""
    feats = torch.randn(b, p_max + 1, width, generator=gen) * 2.0
    mask = torch.ones(b, p_max + 1)
    # sample 0: all present; sample 1: one projectile; sample 2 (if any): none
    if b > 1:
        mask[1, 1:p_max] = 0.0
    if b > 2:
        mask[2, :p_max] = 0.0
    feats = feats * mask[:, :, None]
    return feats, mask


# -- fixtures (small configs of the real architectures) ----------------------------------
TINY_PRIV = privileged_config(hidden=24, token_dim=32)


def tiny_policy(variant: str) -> dict:
    return policy_config(
        variant=variant,
        history_frames=3,
        image_dim=24,
        d_model=32,
        num_layers=2,
        num_heads=4,
        mlp_ratio=2,
        privileged=TINY_PRIV,
    )


TINY_DYNAMICS = dynamics_config(
    history_frames=3,
    image_dim=24,
    d_model=32,
    num_encoder_layers=2,
    num_decoder_layers=2,
    num_heads=4,
    mlp_ratio=2,
    token_dim=32,
)
TINY_PATCH = patch_encoder_config(
    image_height=32, image_width=48, patch_size=8, stem_channels=8, dim=24
)
TINY_DINOV2 = dinov2_config(
    hidden_size=32,
    num_hidden_layers=2,
    num_attention_heads=2,
    pretrained_image_size=56,
    image_size=42,
    token_pool=1,
)


def _cases_file(out: Path, name: str, cases: dict):
    flat = {}
    for case, (ins, outs) in cases.items():
        for k, v in ins.items():
            flat[f"{case}/in/{k}"] = v.detach().clone().contiguous()
        for k, v in outs.items():
            flat[f"{case}/out/{k}"] = v.detach().clone().contiguous()
    save_file(flat, str(out / f"{name}_io.safetensors"))


def run_patch_encoder(c, m, ins):
    return {"tokens": m(ins["images"])}


def run_privileged(c, m, ins):
    return {"tokens": m(ins["features"])}


def run_policy(c, m, ins):
    tokens = ins.get("tokens")
    if tokens is None and "features" in ins:
        tokens = m.privileged(ins["features"])
    mean, log_std, value = m(ins["prev_action"], ins.get("image_tokens"), tokens, ins.get("mask"))
    return {"mean": mean, "log_std": log_std, "value": value}


def run_dynamics(c, m, ins):
    tokens, logits, mask = m(ins["image_tokens"], ins["actions"], ins.get("history_mask"))
    out = {"tokens": tokens, "presence_logits": logits, "mask": mask}
    if "target_tokens" in ins:
        for ordering in ("canonical", "matched"):
            cc = dict(c, ordering=ordering)
            out[f"loss_{ordering}"] = dynamics_loss(
                cc, tokens, logits, ins["target_tokens"], ins["target_mask"]
            ).reshape(1)
    return out


def run_dinov2(c, m, ins):
    out = {}
    if "pixel_values" in ins:
        out["last_hidden_state"] = m(pixel_values=ins["pixel_values"]).last_hidden_state
    if "images" in ins:
        out["patch_tokens"] = dinov2_patch_tokens(c, m, ins["images"])
    return out


KINDS = {
    "patch_encoder": (PatchEncoder, run_patch_encoder),
    "privileged": (PrivilegedEncoder, run_privileged),
    "policy": (Policy, run_policy),
    "dynamics": (Dynamics, run_dynamics),
}


def build(kind: str, config: dict) -> nn.Module:
    if kind == "dinov2":
        return hf_dinov2(config)
    return KINDS[kind][0](config).eval()


def run(kind: str, config: dict, module: nn.Module, ins: dict) -> dict:
    fn = run_dinov2 if kind == "dinov2" else KINDS[kind][1]
    with torch.no_grad():
        return fn(config, module, ins)


def generate(out: Path):
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)

    def model(kind, name, config, seed, cases_fn):
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        m = build(kind, config)
        randomize_(m, gen)
        cases = {case: (ins, run(kind, config, m, ins)) for case, ins in cases_fn(gen).items()}
        save_checkpoint(out, name, kind, config, m)
        _cases_file(out, name, cases)
        return m

    c = TINY_PATCH
    model(
        "patch_encoder",
        "patch_encoder",
        c,
        1,
        lambda g: {
            "batch2": {"images": torch.rand(2, 3, c["image_height"], c["image_width"], generator=g)}
        },
    )
    pc = TINY_PRIV
    model(
        "privileged",
        "privileged",
        pc,
        2,
        lambda g: {
            "batch3": dict(zip(("features", "mask"), privileged_inputs(g, 3, 3, 9), strict=True))
        },
    )
    for i, variant in enumerate(VARIANTS):
        c = tiny_policy(variant)

        def cases(g, c=c):
            frames = {"full": 1, "b1_current_image": 1, "b2_image_history": 3}.get(c["variant"], 0)
            out = {}
            for case, b in (("batch3", 3), ("batch1", 1)):
                ins = {"prev_action": torch.randn(b, 3, generator=g)}
                if frames:
                    ins["image_tokens"] = torch.randn(b, frames, 6, 24, generator=g)
                if VARIANTS[c["variant"]][1]:
                    ins["features"], ins["mask"] = privileged_inputs(g, b, 3, 9)
                out[case] = ins
            if VARIANTS[c["variant"]][1]:
                # predicted tokens (the dynamics module's output) in place of privileged
                ins = dict(out["batch3"])
                del ins["features"]
                ins["tokens"] = torch.randn(3, 4, 32, generator=g)
                out["predicted"] = ins
            return out

        model("policy", f"policy_{variant}", c, 10 + i, cases)

    c = TINY_DYNAMICS

    def dyn_cases(g):
        b, f = 3, c["history_frames"]
        target_tokens = torch.randn(b, c["p_max"] + 1, c["token_dim"], generator=g)
        _, target_mask = privileged_inputs(g, b, c["p_max"], 9)
        hist = torch.ones(b, f)
        hist[1, 0] = 0.0  # an episode younger than the history
        return {
            "batch3": {
                "image_tokens": torch.randn(b, f, 6, 24, generator=g),
                "actions": torch.randn(b, f, 3, generator=g),
                "history_mask": hist,
                "target_tokens": target_tokens,
                "target_mask": target_mask,
            },
            "batch1_full_history": {
                "image_tokens": torch.randn(1, f, 6, 24, generator=g),
                "actions": torch.randn(1, f, 3, generator=g),
            },
        }

    model("dynamics", "dynamics", c, 20, dyn_cases)

    c = TINY_DINOV2
    m = model(
        "dinov2",
        "dinov2",
        c,
        30,
        lambda g: {
            # non-square pixel grid (3 x 4 patches): position-embedding interpolation
            "pixels": {"pixel_values": torch.randn(2, 3, 42, 56, generator=g)},
            # the pretrained grid (4 x 4): no interpolation
            "pixels_native": {"pixel_values": torch.randn(1, 3, 56, 56, generator=g)},
            # the encoder API: resize 50x70 -> 42x42, ImageNet normalization
            "images": {"images": torch.rand(2, 3, 50, 70, generator=g)},
        },
    )
    sd = {k: v.detach().contiguous() for k, v in m.state_dict().items()}
    save_file(hf_to_legacy_names(sd), str(out / "dinov2_hf_legacy.safetensors"))
    save_file(hf_to_hub_names(sd, c["num_hidden_layers"]), str(out / "dinov2_hub.safetensors"))


def write_vits14(out: Path, seed: int = 0):
    """Random full-size ViT-S/14 (HF names) + one 224 px case, for tests and the bench."""
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    c = dinov2_config()
    m = hf_dinov2(c)
    save_checkpoint(out, "dinov2_vits14", "dinov2", c, m)
    g = torch.Generator().manual_seed(seed)
    ins = {"images": torch.rand(1, 3, 224, 224, generator=g)}
    _cases_file(out, "dinov2_vits14", {"img224": (ins, run("dinov2", c, m, ins))})


# -- comparison --------------------------------------------------------------------------
def load_checkpoint(path_stem: Path):
    meta = json.loads(path_stem.with_suffix(".json").read_text())
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(f"{path_stem}.json: not a {FORMAT} v{VERSION} file")
    kind, config = meta["kind"], meta["config"]
    m = build(kind, config)
    sd = load_file(str(path_stem.with_suffix(".safetensors")))
    m.load_state_dict(sd, strict=True)
    return kind, config, m


def read_cases(path: Path) -> dict:
    cases: dict = {}
    for key, t in load_file(str(path)).items():
        case, io, name = key.split("/", 2)
        cases.setdefault(case, ({}, {}))[0 if io == "in" else 1][name] = t
    return cases


def max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    if a.shape != b.shape:
        return math.inf
    return (a.double() - b.double()).abs().max().item() if a.numel() else 0.0


def check_dir(folder: Path, reference: Path | None = None, tol: float = TOLERANCE) -> list[str]:
    """Load every checkpoint in ``folder``, run its io cases, compare with the outputs
    stored there; with ``reference``, also compare files with the same names there."""
    problems = []
    stems = sorted(p.with_suffix("") for p in folder.glob("*.json"))
    if not stems:
        problems.append(f"{folder}: no checkpoints")
    for stem in stems:
        kind, config, m = load_checkpoint(stem)
        io = stem.parent / f"{stem.name}_io.safetensors"
        for case, (ins, outs) in read_cases(io).items():
            got = run(kind, config, m, ins)
            for name, want in outs.items():
                d = max_diff(got[name], want)
                status = "ok" if d <= tol else "MISMATCH"
                print(f"{stem.name}/{case}/{name}: max |diff| {d:.2e} {status}")
                if d > tol:
                    problems.append(f"{stem.name}/{case}/{name}: max |diff| {d:.3e} > {tol}")
    if reference is not None:
        for path in sorted(folder.iterdir()):
            ref = reference / path.name
            if not ref.exists():
                problems.append(f"{ref}: missing from the committed fixtures")
            elif path.suffix == ".json":
                if json.loads(path.read_text()) != json.loads(ref.read_text()):
                    problems.append(f"{path.name}: differs from the committed file")
            else:
                a, b = load_file(str(path)), load_file(str(ref))
                if a.keys() != b.keys():
                    problems.append(f"{path.name}: tensor names differ from the committed file")
                for k in a.keys() & b.keys():
                    if max_diff(a[k], b[k]) > tol:
                        problems.append(f"{path.name}: tensor {k} differs from the committed file")
        for ref in sorted(reference.iterdir()):
            if not (folder / ref.name).exists():
                problems.append(f"{ref.name}: committed but no longer generated")
    return problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--verify", action="store_true", help="regenerate into a temp dir, compare")
    g.add_argument("--check-rust", type=Path, metavar="DIR", help="check Rust-saved checkpoints")
    g.add_argument("--write-vits14", type=Path, metavar="DIR", help="full-size ViT-S/14 weights")
    ap.add_argument("--out", type=Path, default=FIXTURES, help="fixture folder to write")
    args = ap.parse_args(argv)
    torch.use_deterministic_algorithms(True)
    if args.write_vits14:
        write_vits14(args.write_vits14)
        return 0
    if args.check_rust:
        problems = check_dir(args.check_rust)
    elif args.verify:
        with tempfile.TemporaryDirectory() as tmp:
            generate(Path(tmp))
            problems = check_dir(Path(tmp), reference=FIXTURES)
    else:
        generate(args.out)
        problems = check_dir(args.out)
        print(f"wrote {args.out}")
    for p in problems:
        print("FAIL:", p, file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
