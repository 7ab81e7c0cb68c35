"""DUSt3R's asymmetric two-view pointmap network, checkpoint-compatible with the released weights.

An independent torch implementation of `AsymmetricCroCo3DStereo` (naver/dust3r; facts in
`reference/dust3r.md`): a ViT encoder with 2D rotary position embeddings shared by both views,
two transformer decoders that update both views' tokens simultaneously (self-attention, then
cross-attention to the other view's previous tokens), and one head per view (linear +
pixel-shuffle, or DPT). Output activations follow `depth_mode` / `conf_mode`.

Public API (`DESIGN.md`):
- `build_model(**config)`: the reference constructor's keyword arguments (defaults as the
  reference: CroCo's img_size=224, patch_size=16, enc 768x12x12, dec 512x8x16, ...).
- `load(path)`: a released `.pth` (dict with `args`, an argparse.Namespace whose `model` string
  holds the constructor call, and `model`, the state dict) or a safetensors + config.json folder;
  eval mode. The constructor string is parsed with `ast` (literal keyword values only), the
  pickle read with `torch.load(weights_only=True)` allow-listing argparse.Namespace only.
- `preprocess(image, size=512)`: the reference's image loading -> {"img", "true_shape"}.
- `model(view1, view2) -> (pred1, pred2)`: pred1["pts3d"] (B, H, W, 3) view 1's points in
  camera 1's frame, pred1["conf"] (B, H, W); pred2["pts3d_in_other_view"] view 2's points, also
  in camera 1's frame, pred2["conf"]. Raw confidences (>= 1 for conf_mode ("exp", 1, inf)).
  OpenCV camera axes; scale arbitrary (normalised to the pair as in training).

Pixel conventions: `network_intrinsics` / `original_intrinsics` map intrinsics between an image
and its preprocessed version exactly, OpenCV pixel centres (a resize by s maps the continuous
coordinate x + 0.5 to s (x + 0.5); the crop subtracts its offset).
"""

from __future__ import annotations

import argparse
import ast
import json
import logging
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from calib.camera import Intrinsics

logger = logging.getLogger(__name__)

INF = float("inf")
#: Constructor defaults of AsymmetricCroCo3DStereo + CroCoNet (reference `dust3r/model.py`, `croco/models/croco.py`).
DEFAULT_CONFIG: dict[str, Any] = {
    "output_mode": "pts3d",
    "head_type": "linear",
    "depth_mode": ("exp", -INF, INF),
    "conf_mode": ("exp", 1, INF),
    "freeze": "none",
    "landscape_only": True,
    "patch_embed_cls": "PatchEmbedDust3R",
    "img_size": 224,
    "patch_size": 16,
    "mask_ratio": 0.9,
    "enc_embed_dim": 768,
    "enc_depth": 12,
    "enc_num_heads": 12,
    "dec_embed_dim": 512,
    "dec_depth": 8,
    "dec_num_heads": 16,
    "mlp_ratio": 4,
    "norm_im2_in_dec": True,
    "pos_embed": "cosine",
}
#: Configuration of the released DUSt3R_ViTLarge_BaseDecoder_512_dpt checkpoint (as `load` builds it).
CONFIG_512_DPT: dict[str, Any] = {
    "pos_embed": "RoPE100", "patch_embed_cls": "PatchEmbedDust3R", "img_size": (512, 512), "head_type": "dpt",
    "output_mode": "pts3d", "depth_mode": ("exp", -INF, INF), "conf_mode": ("exp", 1, INF),
    "enc_embed_dim": 1024, "enc_depth": 24, "enc_num_heads": 16, "dec_embed_dim": 768, "dec_depth": 12,
    "dec_num_heads": 12, "landscape_only": False,
}
_CONSTRUCTORS = ("AsymmetricCroCo3DStereo",)
_PATCH_EMBEDS = ("PatchEmbedDust3R", "ManyAR_PatchEmbed")
LN_EPS = 1e-6


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not match the network it describes."""


# ----------------------------------------------------------------------------------------------
# building blocks
# ----------------------------------------------------------------------------------------------
class RoPE2D(nn.Module):
    """2D rotary embedding: the first half of each head's channels is rotated by the token's row
    (y), the second half by its column (x); frequencies base^(-2k/D') within a half of size D'."""

    def __init__(self, base: float = 100.0):
        super().__init__()
        self.base = float(base)

    def _cos_sin(self, dim: int, n: int, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        inv_freq = 1.0 / (self.base ** (torch.arange(0, dim, 2, device=device).float() / dim))
        angles = torch.outer(torch.arange(n, device=device, dtype=inv_freq.dtype), inv_freq).to(dtype)
        angles = torch.cat((angles, angles), dim=-1)
        return angles.cos(), angles.sin()

    @staticmethod
    def _rotate_half(t: torch.Tensor) -> torch.Tensor:
        a, b = t.chunk(2, dim=-1)
        return torch.cat((-b, a), dim=-1)

    def _rope1d(self, t: torch.Tensor, pos: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        c = F.embedding(pos, cos)[:, None]
        s = F.embedding(pos, sin)[:, None]
        return t * c + self._rotate_half(t) * s

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """tokens (B, heads, N, head_dim); positions (B, N, 2) integer (row, col)."""
        half = tokens.shape[-1] // 2
        cos, sin = self._cos_sin(half, int(positions.max()) + 1, tokens.device, tokens.dtype)
        y, x = tokens.chunk(2, dim=-1)
        return torch.cat((self._rope1d(y, positions[..., 0], cos, sin),
                          self._rope1d(x, positions[..., 1], cos, sin)), dim=-1)


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    # softmax(q k^T / sqrt(d)) v, as the reference computes it explicitly
    return F.scaled_dot_product_attention(q, k, v)


class Attention(nn.Module):
    """Self-attention; qkv output channels ordered (3, heads, head_dim) as the reference."""

    def __init__(self, dim: int, num_heads: int, rope: RoPE2D | None):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        if self.rope is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        return self.proj(_attend(q, k, v).transpose(1, 2).reshape(B, N, C))


class CrossAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int, rope: RoPE2D | None):
        super().__init__()
        self.num_heads = num_heads
        self.projq = nn.Linear(dim, dim, bias=True)
        self.projk = nn.Linear(dim, dim, bias=True)
        self.projv = nn.Linear(dim, dim, bias=True)
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def _heads(self, t: torch.Tensor) -> torch.Tensor:
        B, N, C = t.shape
        return t.reshape(B, N, self.num_heads, C // self.num_heads).transpose(1, 2)

    def forward(self, query, key, value, qpos, kpos) -> torch.Tensor:
        B, N, C = query.shape
        q, k, v = self._heads(self.projq(query)), self._heads(self.projk(key)), self._heads(self.projv(value))
        if self.rope is not None:
            q, k = self.rope(q, qpos), self.rope(k, kpos)
        return self.proj(_attend(q, k, v).transpose(1, 2).reshape(B, N, C))


class Block(nn.Module):
    """Pre-norm encoder block: x += attn(norm1 x); x += mlp(norm2 x)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, rope: RoPE2D | None):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = Attention(dim, num_heads, rope)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), pos)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """Self-attention on norm1, cross-attention from norm2(x) to norm_y(y), MLP on norm3."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, rope: RoPE2D | None, norm_mem: bool = True):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = Attention(dim, num_heads, rope)
        self.cross_attn = CrossAttention(dim, num_heads, rope)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.norm3 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.norm_y = nn.LayerNorm(dim, eps=LN_EPS) if norm_mem else nn.Identity()

    def forward(self, x, y, xpos, ypos) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), xpos)
        y_ = self.norm_y(y)
        x = x + self.cross_attn(self.norm2(x), y_, y_, xpos, ypos)
        return x + self.mlp(self.norm3(x))


class PatchEmbed(nn.Module):
    """Stride-p convolution to tokens (row-major) + their (row, col) positions.

    `many_ar` reproduces ManyAR_PatchEmbed: the batch is landscape in memory and the images whose
    true_shape is portrait are stored transposed (they are embedded transposed back)."""

    def __init__(self, patch_size: int, dim: int, many_ar: bool = False):
        super().__init__()
        self.patch_size = patch_size
        self.many_ar = many_ar
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)
        self.norm = nn.Identity()

    @staticmethod
    def positions(rows: int, cols: int, batch: int, device) -> torch.Tensor:
        y, x = torch.meshgrid(torch.arange(rows, device=device), torch.arange(cols, device=device), indexing="ij")
        return torch.stack([y.reshape(-1), x.reshape(-1)], dim=-1)[None].expand(batch, -1, -1)

    def forward(self, img: torch.Tensor, true_shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, _, H, W = img.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {W}x{H} is not a multiple of the patch size {p}")
        if not self.many_ar:
            x = self.proj(img).flatten(2).transpose(1, 2)
            return self.norm(x), self.positions(H // p, W // p, B, img.device)
        if W < H:
            raise ValueError(f"ManyAR_PatchEmbed needs landscape images in memory, got {W}x{H}")
        portrait = true_shape[:, 0] > true_shape[:, 1]
        x = img.new_zeros((B, (H // p) * (W // p), self.proj.out_channels))
        pos = torch.zeros((B, x.shape[1], 2), dtype=torch.long, device=img.device)
        land = ~portrait
        if land.any():
            x[land] = self.proj(img[land]).flatten(2).transpose(1, 2).to(x.dtype)
            pos[land] = self.positions(H // p, W // p, int(land.sum()), img.device)
        if portrait.any():
            x[portrait] = self.proj(img[portrait].swapaxes(-1, -2)).flatten(2).transpose(1, 2).to(x.dtype)
            pos[portrait] = self.positions(W // p, H // p, int(portrait.sum()), img.device)
        return self.norm(x), pos


# ----------------------------------------------------------------------------------------------
# heads and output activations
# ----------------------------------------------------------------------------------------------
def _activate_points(xyz: torch.Tensor, mode: tuple) -> torch.Tensor:
    kind, vmin, vmax = mode
    if kind == "linear":
        return xyz if (vmin == -INF and vmax == INF) else xyz.clip(min=vmin, max=vmax)
    d = xyz.norm(dim=-1, keepdim=True)
    unit = xyz / d.clip(min=1e-8)
    if kind == "square":
        return unit * d.square()
    if kind == "exp":
        return unit * torch.expm1(d)
    raise ValueError(f"unknown depth_mode {kind!r}")


def _activate_conf(x: torch.Tensor, mode: tuple) -> torch.Tensor:
    kind, vmin, vmax = mode
    if kind == "exp":
        return vmin + x.exp().clip(max=vmax - vmin)
    if kind == "sigmoid":
        return (vmax - vmin) * torch.sigmoid(x) + vmin
    raise ValueError(f"unknown conf_mode {kind!r}")


def postprocess(out: torch.Tensor, depth_mode: tuple, conf_mode: tuple | None) -> dict[str, torch.Tensor]:
    """(B, 3 [+1], H, W) head output -> {"pts3d": (B, H, W, 3), "conf": (B, H, W)}."""
    fmap = out.permute(0, 2, 3, 1)
    res = {"pts3d": _activate_points(fmap[..., 0:3], depth_mode)}
    if conf_mode is not None:
        res["conf"] = _activate_conf(fmap[..., 3], conf_mode)
    return res


class LinearHead(nn.Module):
    """Last decoder tokens -> (3 + conf) * p^2 channels -> pixel shuffle to full resolution."""

    def __init__(self, dec_dim: int, patch_size: int, depth_mode: tuple, conf_mode: tuple | None):
        super().__init__()
        self.patch_size = patch_size
        self.depth_mode, self.conf_mode = depth_mode, conf_mode
        self.proj = nn.Linear(dec_dim, (3 + bool(conf_mode)) * patch_size**2)

    def forward(self, tokens: list[torch.Tensor], shape: tuple[int, int]) -> dict[str, torch.Tensor]:
        H, W = shape
        t = tokens[-1]
        B = t.shape[0]
        feat = self.proj(t).transpose(-1, -2).reshape(B, -1, H // self.patch_size, W // self.patch_size)
        return postprocess(F.pixel_shuffle(feat, self.patch_size), self.depth_mode, self.conf_mode)


class ResidualConvUnit(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, 1, 1, bias=True)
        self.conv2 = nn.Conv2d(ch, ch, 3, 1, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(F.relu(x)))) + x


class FusionBlock(nn.Module):
    """output = x0 (+ RCU1(x1)); RCU2; x2 bilinear (align_corners); 1x1 out_conv."""

    def __init__(self, ch: int):
        super().__init__()
        self.out_conv = nn.Conv2d(ch, ch, 1, 1, 0, bias=True)
        self.resConfUnit1 = ResidualConvUnit(ch)
        self.resConfUnit2 = ResidualConvUnit(ch)

    def forward(self, x0: torch.Tensor, x1: torch.Tensor | None = None) -> torch.Tensor:
        out = x0 if x1 is None else x0 + self.resConfUnit1(x1)
        out = self.resConfUnit2(out)
        out = F.interpolate(out, scale_factor=2, mode="bilinear", align_corners=True)
        return self.out_conv(out)


class Interpolate(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class _Scratch(nn.Module):
    def __init__(self, layer_dims: list[int], feature_dim: int):
        super().__init__()
        for k, d in enumerate(layer_dims, 1):
            setattr(self, f"layer{k}_rn", nn.Conv2d(d, feature_dim, 3, 1, 1, bias=False))
        # the reference also lists the same four convolutions as a ModuleList (two names per tensor)
        self.layer_rn = nn.ModuleList([getattr(self, f"layer{k}_rn") for k in range(1, 5)])
        for k in range(1, 5):
            setattr(self, f"refinenet{k}", FusionBlock(feature_dim))


class DPTAdapter(nn.Module):
    """DPT decoder over 4 token sets (hooks): to 1/4, 1/8, 1/16, 1/32 scale, fuse 4->1, head."""

    def __init__(self, hooks: list[int], dim_tokens: list[int], num_channels: int,
                 layer_dims=(96, 192, 384, 768), feature_dim: int = 256, last_dim: int = 128, patch_size: int = 16):
        super().__init__()
        self.hooks = list(hooks)
        self.patch_size = patch_size
        ld = list(layer_dims)
        self.scratch = _Scratch(ld, feature_dim)
        self.head = nn.Sequential(
            nn.Conv2d(feature_dim, feature_dim // 2, 3, 1, 1), Interpolate(),
            nn.Conv2d(feature_dim // 2, last_dim, 3, 1, 1), nn.ReLU(True),
            nn.Conv2d(last_dim, num_channels, 1, 1, 0),
        )
        self.act_postprocess = nn.ModuleList([
            nn.Sequential(nn.Conv2d(dim_tokens[0], ld[0], 1), nn.ConvTranspose2d(ld[0], ld[0], 4, 4, 0)),
            nn.Sequential(nn.Conv2d(dim_tokens[1], ld[1], 1), nn.ConvTranspose2d(ld[1], ld[1], 2, 2, 0)),
            nn.Sequential(nn.Conv2d(dim_tokens[2], ld[2], 1)),
            nn.Sequential(nn.Conv2d(dim_tokens[3], ld[3], 1), nn.Conv2d(ld[3], ld[3], 3, 2, 1)),
        ])

    def forward(self, tokens: list[torch.Tensor], shape: tuple[int, int]) -> torch.Tensor:
        nh, nw = shape[0] // self.patch_size, shape[1] // self.patch_size
        layers = [tokens[h] for h in self.hooks]
        layers = [t.transpose(1, 2).reshape(t.shape[0], t.shape[2], nh, nw) for t in layers]
        layers = [post(t) for post, t in zip(self.act_postprocess, layers)]
        layers = [rn(t) for rn, t in zip(self.scratch.layer_rn, layers)]
        s = self.scratch
        path4 = s.refinenet4(layers[3])[:, :, : layers[2].shape[2], : layers[2].shape[3]]
        path3 = s.refinenet3(path4, layers[2])
        path2 = s.refinenet2(path3, layers[1])
        path1 = s.refinenet1(path2, layers[0])
        return self.head(path1)


class DPTHead(nn.Module):
    def __init__(self, dpt: DPTAdapter, depth_mode: tuple, conf_mode: tuple | None):
        super().__init__()
        self.dpt = dpt
        self.depth_mode, self.conf_mode = depth_mode, conf_mode

    def forward(self, tokens: list[torch.Tensor], shape: tuple[int, int]) -> dict[str, torch.Tensor]:
        return postprocess(self.dpt(tokens, shape), self.depth_mode, self.conf_mode)


# ----------------------------------------------------------------------------------------------
# the network
# ----------------------------------------------------------------------------------------------
class AsymmetricDust3R(nn.Module):
    """The two-view network; see the module docstring for inputs, outputs and frames.

    `config` holds the (normalised) constructor arguments; `save_pth` / `save_pretrained` write
    them back in the two checkpoint forms."""

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.config = config
        c = config
        self.patch_size = int(c["patch_size"])
        self.img_size = tuple(c["img_size"])
        self.depth_mode, self.conf_mode = c["depth_mode"], c["conf_mode"]
        self.landscape_only = bool(c["landscape_only"])
        self.dec_depth = int(c["dec_depth"])
        rope = RoPE2D(_rope_base(c["pos_embed"]))
        ed, dd = int(c["enc_embed_dim"]), int(c["dec_embed_dim"])
        self.patch_embed = PatchEmbed(self.patch_size, ed, many_ar=c["patch_embed_cls"] == "ManyAR_PatchEmbed")
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dd))  # CroCo pretraining; unused at inference
        self.enc_blocks = nn.ModuleList([Block(ed, int(c["enc_num_heads"]), c["mlp_ratio"], rope)
                                         for _ in range(int(c["enc_depth"]))])
        self.enc_norm = nn.LayerNorm(ed, eps=LN_EPS)
        self.decoder_embed = nn.Linear(ed, dd, bias=True)
        dec_args = (dd, int(c["dec_num_heads"]), c["mlp_ratio"], rope, bool(c["norm_im2_in_dec"]))
        self.dec_blocks = nn.ModuleList([DecoderBlock(*dec_args) for _ in range(self.dec_depth)])
        self.dec_blocks2 = nn.ModuleList([DecoderBlock(*dec_args) for _ in range(self.dec_depth)])
        self.dec_norm = nn.LayerNorm(dd, eps=LN_EPS)
        self.downstream_head1 = self._make_head(c, ed, dd)
        self.downstream_head2 = self._make_head(c, ed, dd)

    @staticmethod
    def _make_head(c: dict[str, Any], ed: int, dd: int) -> nn.Module:
        has_conf = c["conf_mode"] is not None
        if c["head_type"] == "linear":
            return LinearHead(dd, int(c["patch_size"]), c["depth_mode"], c["conf_mode"])
        d = int(c["dec_depth"])
        hooks = [0, d * 2 // 4, d * 3 // 4, d]
        dpt = DPTAdapter(hooks, [ed, dd, dd, dd], 3 + has_conf, patch_size=int(c["patch_size"]))
        return DPTHead(dpt, c["depth_mode"], c["conf_mode"])

    # --- forward -------------------------------------------------------------------------
    def _encode(self, img: torch.Tensor, true_shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x, pos = self.patch_embed(img, true_shape)
        for blk in self.enc_blocks:
            x = blk(x, pos)
        return self.enc_norm(x), pos

    def _decode(self, f1, pos1, f2, pos2) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        out1, out2 = [f1], [f2]  # encoder output first (the DPT hook 0)
        x1, x2 = self.decoder_embed(f1), self.decoder_embed(f2)
        for blk1, blk2 in zip(self.dec_blocks, self.dec_blocks2):
            x1, x2 = blk1(x1, x2, pos1, pos2), blk2(x2, x1, pos2, pos1)  # simultaneous update
            out1.append(x1)
            out2.append(x2)
        out1[-1], out2[-1] = self.dec_norm(out1[-1]), self.dec_norm(out2[-1])
        return out1, out2

    def _head(self, head: nn.Module, tokens: list[torch.Tensor], true_shape: torch.Tensor,
              img_shape: tuple[int, int]) -> dict[str, torch.Tensor]:
        if not self.landscape_only:
            return head(tokens, img_shape)
        # the reference's transpose_to_landscape: portrait true shapes run the head transposed
        H, W = int(true_shape.min()), int(true_shape.max())
        portrait = true_shape[:, 0] > true_shape[:, 1]
        if not portrait.any():
            return head(tokens, (H, W))
        if portrait.all():
            return {k: v.swapaxes(1, 2) for k, v in head(tokens, (W, H)).items()}
        land = ~portrait
        r_land = head([t[land] for t in tokens], (H, W))
        r_port = {k: v.swapaxes(1, 2) for k, v in head([t[portrait] for t in tokens], (W, H)).items()}
        out = {}
        for k, v in r_land.items():
            full = v.new_empty((len(true_shape), *v.shape[1:]))
            full[land], full[portrait] = v, r_port[k]
            out[k] = full
        return out

    def forward(self, view1: dict[str, Any], view2: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        img1, img2 = view1["img"], view2["img"]
        shape1 = _true_shape(view1, img1)
        shape2 = _true_shape(view2, img2)
        if img1.shape[-2:] == img2.shape[-2:]:
            f, pos = self._encode(torch.cat((img1, img2)), torch.cat((shape1, shape2)))
            f1, f2 = f.chunk(2)
            pos1, pos2 = pos.chunk(2)
        else:
            f1, pos1 = self._encode(img1, shape1)
            f2, pos2 = self._encode(img2, shape2)
        dec1, dec2 = self._decode(f1, pos1, f2, pos2)
        with torch.autocast(device_type=img1.device.type, enabled=False):  # heads in float32
            res1 = self._head(self.downstream_head1, [t.float() for t in dec1], shape1, tuple(img1.shape[-2:]))
            res2 = self._head(self.downstream_head2, [t.float() for t in dec2], shape2, tuple(img2.shape[-2:]))
        res2["pts3d_in_other_view"] = res2.pop("pts3d")
        return res1, res2

    # --- saving --------------------------------------------------------------------------
    def constructor_string(self) -> str:
        """The reference's `args.model` form of this configuration (`inf` spelt as a name)."""
        parts = [f"{k}={_literal(v)}" for k, v in self.config.items() if DEFAULT_CONFIG.get(k, object()) != v]
        return f"AsymmetricCroCo3DStereo({', '.join(parts)})"

    def save_pth(self, path: str | Path) -> Path:
        """Write the released `.pth` form: {"args": Namespace(model=<constructor>), "model": state_dict}."""
        path = Path(path)
        torch.save({"args": argparse.Namespace(model=self.constructor_string()), "model": self.state_dict()}, path)
        return path

    def save_pretrained(self, folder: str | Path) -> Path:
        """Write `config.json` + `model.safetensors` (one name per shared DPT tensor), as on the Hub."""
        from safetensors.torch import save_model

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        cfg = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.config.items()}
        (folder / "config.json").write_text(json.dumps(cfg, indent=2))
        save_model(self, str(folder / "model.safetensors"))
        return folder


def _true_shape(view: dict[str, Any], img: torch.Tensor) -> torch.Tensor:
    ts = view.get("true_shape")
    if ts is None:
        return torch.tensor(img.shape[-2:], device=img.device)[None].repeat(img.shape[0], 1)
    ts = torch.as_tensor(np.asarray(ts) if not torch.is_tensor(ts) else ts, device=img.device).reshape(-1, 2)
    return ts.repeat(img.shape[0], 1) if ts.shape[0] == 1 and img.shape[0] > 1 else ts


def _literal(v: Any) -> str:
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, tuple):
        return "(" + ", ".join(_literal(x) for x in v) + ("," if len(v) == 1 else "") + ")"
    if isinstance(v, list):
        return "[" + ", ".join(_literal(x) for x in v) + "]"
    return repr(v)


def _rope_base(pos_embed: str) -> float:
    m = re.fullmatch(r"RoPE(\d+(?:\.\d+)?)", str(pos_embed))
    if not m:
        raise ValueError(f"pos_embed {pos_embed!r} is not supported (only RoPE<base>, e.g. 'RoPE100', as every "
                         "released DUSt3R checkpoint; the 'cosine' absolute embedding is not implemented)")
    return float(m.group(1))


def _mode(value: Any, name: str) -> tuple | None:
    if value is None:
        return None
    if not isinstance(value, (tuple, list)) or len(value) != 3 or not isinstance(value[0], str):
        raise ValueError(f"{name} must be (kind, vmin, vmax), got {value!r}")
    return (value[0], float(value[1]), float(value[2]))


def normalise_config(**config: Any) -> dict[str, Any]:
    """Reference defaults filled in, tuples for modes and sizes, checked like the reference."""
    unknown = set(config) - set(DEFAULT_CONFIG)
    if unknown:
        raise ValueError(f"unknown DUSt3R constructor argument(s): {', '.join(sorted(unknown))}")
    c = {**DEFAULT_CONFIG, **config}
    img = c["img_size"]
    c["img_size"] = (int(img), int(img)) if isinstance(img, (int, float)) else tuple(int(x) for x in img)
    c["depth_mode"] = _mode(c["depth_mode"], "depth_mode")
    c["conf_mode"] = _mode(c["conf_mode"], "conf_mode")
    if c["depth_mode"] is None:
        raise ValueError("depth_mode must not be None")
    if c["output_mode"] != "pts3d":
        raise ValueError(f"output_mode {c['output_mode']!r} is not supported (only 'pts3d')")
    if c["head_type"] not in ("linear", "dpt"):
        raise ValueError(f"head_type {c['head_type']!r} is not supported ('linear' or 'dpt')")
    if c["head_type"] == "dpt":
        if int(c["dec_depth"]) <= 9:
            raise ValueError(f"the DPT head needs dec_depth >= 10 (hooks at 1/2, 3/4 and the last layer), got {c['dec_depth']}")
        if int(c["patch_size"]) != 16:
            raise ValueError("the DPT head is built for patch_size 16")
    if c["patch_embed_cls"] not in _PATCH_EMBEDS:
        raise ValueError(f"patch_embed_cls {c['patch_embed_cls']!r} is not supported ({', '.join(_PATCH_EMBEDS)})")
    for dim, heads in (("enc_embed_dim", "enc_num_heads"), ("dec_embed_dim", "dec_num_heads")):
        if int(c[dim]) % int(c[heads]) or (int(c[dim]) // int(c[heads])) % 4:
            raise ValueError(f"{dim}={c[dim]} must split into {c[heads]} heads whose size is a multiple of 4 (2D RoPE)")
    _rope_base(c["pos_embed"])
    return c


def build_model(**config: Any) -> AsymmetricDust3R:
    """The network for the reference constructor's keyword arguments (see DEFAULT_CONFIG).

    Parameters are initialised like torch's layer defaults (the reference's training init is
    irrelevant for loading); build on the meta device with `with torch.device("meta"):`."""
    return AsymmetricDust3R(normalise_config(**config))


# ----------------------------------------------------------------------------------------------
# checkpoints
# ----------------------------------------------------------------------------------------------
_NAMES = {"inf": INF, "nan": float("nan"), "True": True, "False": False, "None": None}


def _eval_literal(node: ast.AST, where: str) -> Any:
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float, str, bool, type(None))):
        return node.value
    if isinstance(node, ast.Name) and node.id in _NAMES:
        return _NAMES[node.id]
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _eval_literal(node.operand, where)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return -v if isinstance(node.op, ast.USub) else v
    if isinstance(node, (ast.Tuple, ast.List)):
        items = [_eval_literal(e, where) for e in node.elts]
        return tuple(items) if isinstance(node, ast.Tuple) else items
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "float"
            and len(node.args) == 1 and not node.keywords and isinstance(node.args[0], ast.Constant)
            and str(node.args[0].value).lower() in ("inf", "-inf", "nan")):
        return float(node.args[0].value)
    raise CheckpointError(f"{where}: constructor argument is not a literal: {ast.unparse(node)!r}")


def parse_constructor(text: str, where: str = "checkpoint") -> dict[str, Any]:
    """Keyword arguments of a `AsymmetricCroCo3DStereo(...)` string, without evaluating it."""
    try:
        tree = ast.parse(str(text).strip(), mode="eval")
    except SyntaxError as exc:
        raise CheckpointError(f"{where}: cannot parse the model constructor string ({exc.msg})") from None
    call = tree.body
    if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name) or call.func.id not in _CONSTRUCTORS:
        raise CheckpointError(f"{where}: model string is not a call of {' or '.join(_CONSTRUCTORS)}: {text[:80]!r}")
    if call.args or any(k.arg is None for k in call.keywords):
        raise CheckpointError(f"{where}: the model constructor may only have keyword arguments")
    return {k.arg: _eval_literal(k.value, where) for k in call.keywords}


def _inference_config(kwargs: dict[str, Any]) -> dict[str, Any]:
    """As the reference's load_model: the plain patch embedding and native portrait images."""
    out = dict(kwargs)
    if out.get("patch_embed_cls") == "ManyAR_PatchEmbed":
        out["patch_embed_cls"] = "PatchEmbedDust3R"
    out["landscape_only"] = False
    return out


@dataclass
class LoadReport:
    """What `load` did: the source, its form, keys filled from their alias or from dec_blocks,
    and unexpected keys ignored."""

    path: str
    form: str
    config: dict[str, Any]
    aliased: list[str]
    copied_from_dec_blocks: int
    unexpected: list[str]

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["config"] = {k: _literal(v) if isinstance(v, (tuple, float)) else v for k, v in self.config.items()}
        return d


def _read_pth(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    import pickle

    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            try:  # memory-mapped: the 2.3 GB released file is not copied into memory twice
                ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
            except RuntimeError as exc:
                if "mmap" not in str(exc):
                    raise
                ckpt = torch.load(path, map_location="cpu", weights_only=True)  # legacy (non-zip) format
    except pickle.UnpicklingError as exc:
        # torch's message advises weights_only=False; keep only what it found
        found = [ln.strip() for ln in str(exc).splitlines() if "Unsupported" in ln or "unsupported" in ln]
        detail = found[0] if found else "not a torch checkpoint of tensors"
        raise CheckpointError(f"{path}: refused to unpickle (only tensors, plain containers and "
                              f"argparse.Namespace are allowed): {detail}") from None
    except (RuntimeError, EOFError, OSError) as exc:
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({exc})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "args" not in ckpt:
        raise CheckpointError(f"{path}: expected a dict with 'args' and 'model' (a DUSt3R .pth), got "
                              f"{type(ckpt).__name__} with keys {sorted(ckpt)[:8] if isinstance(ckpt, dict) else '-'}")
    model_str = getattr(ckpt["args"], "model", None)
    if not isinstance(model_str, str):
        raise CheckpointError(f"{path}: args.model is missing (the constructor string)")
    state = ckpt["model"]
    if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
        raise CheckpointError(f"{path}: 'model' is not a state dict of tensors")
    return parse_constructor(model_str, str(path)), state


def _read_safetensors(folder: Path, file: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    from safetensors.torch import load_file

    cfg_path = folder / "config.json"
    if not cfg_path.is_file():
        raise CheckpointError(f"{folder}: config.json is missing beside {file.name}")
    try:
        cfg = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{cfg_path}: not valid JSON ({exc})") from None
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{cfg_path}: expected an object of constructor arguments")
    cfg = {k: v for k, v in cfg.items() if k in DEFAULT_CONFIG}
    try:
        return cfg, load_file(str(file))
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error types
        raise CheckpointError(f"{file}: not a readable safetensors file ({exc})") from None


def _fill_keys(state: dict[str, torch.Tensor], expected: set[str]) -> tuple[dict[str, torch.Tensor], list[str], int]:
    """Accept both names of the shared DPT convolutions and CroCo checkpoints without dec_blocks2."""
    state = dict(state)
    aliased = []
    for key in sorted(expected - set(state)):
        m = re.fullmatch(r"(.*scratch\.)layer(\d)_rn\.weight", key)
        alt = f"{m.group(1)}layer_rn.{int(m.group(2)) - 1}.weight" if m else None
        m = re.fullmatch(r"(.*scratch\.)layer_rn\.(\d)\.weight", key)
        alt = f"{m.group(1)}layer{int(m.group(2)) + 1}_rn.weight" if m else alt
        if alt is not None and alt in state:
            state[key] = state[alt]
            aliased.append(key)
    copied = 0
    if not any(k.startswith("dec_blocks2.") for k in state):
        for key in list(state):
            if key.startswith("dec_blocks."):
                state["dec_blocks2." + key[len("dec_blocks."):]] = state[key].clone()
                copied += 1
    return state, aliased, copied


def load(path: str | Path, strict_unexpected: bool = False) -> AsymmetricDust3R:
    """Load a DUSt3R checkpoint (eval mode, float32, CPU).

    path: a `.pth` of the released form, a `model.safetensors` with `config.json` beside it, or
    a folder holding them. Missing keys or shape mismatches raise CheckpointError; unexpected keys
    are logged (and raise with `strict_unexpected`). `model.load_report` tells what was done."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: DUSt3R checkpoint not found; download DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth from "
            "naver/dust3r (or the naver/DUSt3R_ViTLarge_BaseDecoder_512_dpt Hugging Face folder with "
            "config.json + model.safetensors) and pass its path")
    if path.is_dir():
        file = path / "model.safetensors"
        if not file.is_file():
            raise CheckpointError(f"{path}: folder has no model.safetensors")
        form = "safetensors"
        kwargs, state = _read_safetensors(path, file)
    elif path.suffix == ".safetensors":
        form = "safetensors"
        kwargs, state = _read_safetensors(path.parent, path)
    else:
        form = "pth"
        kwargs, state = _read_pth(path)
    try:
        config = normalise_config(**_inference_config(kwargs))
    except ValueError as exc:
        raise CheckpointError(f"{path}: unsupported model configuration: {exc}") from None
    with torch.device("meta"):
        model = AsymmetricDust3R(config)
    expected = set(model.state_dict())
    state, aliased, copied = _fill_keys(state, expected)
    missing = sorted(expected - set(state))
    unexpected = sorted(set(state) - expected)
    if missing:
        raise CheckpointError(f"{path}: checkpoint does not match its configuration: {len(missing)} missing key(s), "
                              f"e.g. {', '.join(missing[:5])}")
    wrong = [f"{k} {tuple(state[k].shape)} vs {tuple(v.shape)}" for k, v in model.state_dict().items()
             if tuple(state[k].shape) != tuple(v.shape)]
    if wrong:
        raise CheckpointError(f"{path}: checkpoint does not match its configuration: {len(wrong)} shape "
                              f"mismatch(es), e.g. {'; '.join(wrong[:3])}")
    if unexpected:
        msg = f"{path}: {len(unexpected)} unexpected key(s) ignored, e.g. {', '.join(unexpected[:5])}"
        if strict_unexpected:
            raise CheckpointError(msg)
        logger.warning(msg)
    model.load_state_dict({k: state[k].float() for k in expected}, strict=True, assign=True)
    model.eval()
    model.load_report = LoadReport(str(path), form, config, aliased, copied, unexpected)
    logger.info("loaded DUSt3R %s checkpoint %s (%s head, enc %dx%d, dec %dx%d)", form, path, config["head_type"],
                config["enc_embed_dim"], config["enc_depth"], config["dec_embed_dim"], config["dec_depth"])
    return model


def network_size(model: AsymmetricDust3R) -> int:
    """The `size` to preprocess images for this model: 224 for 224-trained models, else the
    training long side (512 for the released 512 models)."""
    return int(max(model.img_size))


# ----------------------------------------------------------------------------------------------
# preprocessing (reference: dust3r/utils/image.py::load_images) and the intrinsics mapping
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NetworkFrame:
    """How an image of `original` (width, height) becomes the network input: resized to `resized`
    (width, height) with `resample` ("lanczos" to shrink, "bicubic" otherwise), then cropped to
    the window [left, left + width) x [top, top + height) of the resized image."""

    original: tuple[int, int]
    resized: tuple[int, int]
    left: int
    top: int
    width: int
    height: int
    resample: str

    @property
    def scale(self) -> tuple[float, float]:
        """(s_x, s_y) = resized / original; they differ slightly through rounding."""
        return self.resized[0] / self.original[0], self.resized[1] / self.original[1]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def network_frame(width: int, height: int, size: int = 512, square_ok: bool = False,
                  patch_size: int = 16) -> NetworkFrame:
    """The reference's resize + crop for an image of width x height.

    size 224: long side -> round(224 * max(W/H, H/W)) (the short side becomes ~224), then a
    centred square crop of 2 * min(W//2, H//2). Other sizes: long side -> size, then a centred
    crop to multiples of patch_size about (W//2, H//2); a square result becomes 4:3 (e.g.
    512x384) unless square_ok. Each resized dimension is round(x * L / max(W, H)); LANCZOS when
    shrinking (max(W, H) > L), BICUBIC otherwise."""
    if width < 1 or height < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    long_edge = round(size * max(width / height, height / width)) if size == 224 else size
    S = max(width, height)
    resample = "lanczos" if S > long_edge else "bicubic"
    W, H = (round(x * long_edge / S) for x in (width, height))
    cx, cy = W // 2, H // 2
    if size == 224:
        half = min(cx, cy)
        left, top, right, bottom = cx - half, cy - half, cx + half, cy + half
    else:
        halfw = ((2 * cx) // patch_size) * patch_size / 2
        halfh = ((2 * cy) // patch_size) * patch_size / 2
        if not square_ok and W == H:
            halfh = 3 * halfw / 4
        # PIL rounds the crop box; these are integers for any even multiple of 8
        left, top, right, bottom = (round(v) for v in (cx - halfw, cy - halfh, cx + halfw, cy + halfh))
    if right <= left or bottom <= top:
        raise ValueError(f"image {width}x{height} is too small for the network (crop {right - left}x{bottom - top})")
    return NetworkFrame((width, height), (W, H), left, top, right - left, bottom - top, resample)


def network_intrinsics(intrinsics: Intrinsics, size: int = 512, square_ok: bool = False,
                       patch_size: int = 16) -> Intrinsics:
    """Intrinsics of the preprocessed image: f' = f s, c' = (c + 0.5) s - 0.5 - crop offset per axis."""
    fr = network_frame(intrinsics.width, intrinsics.height, size, square_ok, patch_size)
    return intrinsics.resized_to(*fr.resized).cropped(fr.left, fr.top, fr.width, fr.height)


def original_intrinsics(net_intrinsics: Intrinsics, width: int, height: int, size: int = 512,
                        square_ok: bool = False, patch_size: int = 16) -> Intrinsics:
    """Inverse of `network_intrinsics` for an original image of width x height: add the crop
    offset back, then undo the resize (c = (c' + offset + 0.5) / s - 0.5, f = f' / s)."""
    fr = network_frame(width, height, size, square_ok, patch_size)
    if (net_intrinsics.width, net_intrinsics.height) != (fr.width, fr.height):
        raise ValueError(f"intrinsics are for {net_intrinsics.width}x{net_intrinsics.height}, the network "
                         f"frame of a {width}x{height} image is {fr.width}x{fr.height}")
    resized = Intrinsics(net_intrinsics.fx, net_intrinsics.fy, net_intrinsics.cx + fr.left,
                         net_intrinsics.cy + fr.top, *fr.resized)
    return resized.resized_to(width, height)


def _to_pil(image: Any):
    from PIL import Image, ImageOps

    if isinstance(image, (str, Path)):
        path = Path(image)
        try:
            img = Image.open(path)
            img = ImageOps.exif_transpose(img)
            return img.convert("RGB")
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: image file does not exist") from None
        except OSError as exc:
            raise ValueError(f"{path}: not a readable image ({exc})") from None
    if isinstance(image, Image.Image):
        return ImageOps.exif_transpose(image).convert("RGB")
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"image array must be (H, W), (H, W, 3) or (H, W, 4), got {arr.shape}")
    arr = arr[..., :3]
    if arr.dtype != np.uint8:
        # float images in [0, 1] (the project's internal form) to 8 bits, as a file would hold them
        arr = np.clip(np.round(np.asarray(arr, np.float64) * 255.0), 0, 255).astype(np.uint8)
    return Image.fromarray(np.ascontiguousarray(arr), "RGB")


def preprocess(image: Any, size: int = 512, square_ok: bool = False, patch_size: int = 16) -> dict[str, Any]:
    """The reference's image loading for one image: EXIF transpose, RGB, resize + crop as
    `network_frame`, then [0, 1] -> (x - 0.5) / 0.5.

    image: a path, a PIL image, or an (H, W[, 3]) array (uint8, or float in [0, 1]).
    Returns {"img": (1, 3, H, W) float32 in [-1, 1], "true_shape": int32 array [[H, W]]}."""
    from PIL import Image

    pil = _to_pil(image)
    fr = network_frame(pil.width, pil.height, size, square_ok, patch_size)
    filt = Image.LANCZOS if fr.resample == "lanczos" else Image.BICUBIC
    pil = pil.resize(fr.resized, filt)
    pil = pil.crop((fr.left, fr.top, fr.left + fr.width, fr.top + fr.height))
    t = torch.from_numpy(np.asarray(pil, dtype=np.uint8).copy()).permute(2, 0, 1).float().div(255)
    t = (t - 0.5) / 0.5
    return {"img": t[None], "true_shape": np.int32([[fr.height, fr.width]])}
