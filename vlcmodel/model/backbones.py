"""Named frame encoders (open_clip style): an architecture config by name, one construction path for build and load.

`--clip NAME` picks a named architecture trained from random weights, or else a CLIP hub id / local dir
(pretrained). A named architecture is a JSON-able config: `vision_kind` ("clip": a Hugging Face
CLIPVisionModelWithProjection; "conv": `ConvFrameEncoder`) and its `vision_config`. The checkpoint's
config.json stores both, and `build_vision` rebuilds the module from them, the same call at build and at
load time.

- tiny:           a 2-layer ViT, patch 16 (16 patches at 64 px): fast, for tests and demos.
- vit-b32-random: ViT-B/32 shapes with random weights (benchmarks of the paper-sized model).
- conv:           4 stride-2 conv layers with GroupNorm, the 4 x 4 map flattened -> embed_dim. Trained from
                  scratch on small data on a CPU it learns Meta-World success where the tiny ViT does not
                  (docs/critic-learning.md): it keeps where things are in the frame, which is what tells a
                  success from a failure of the same task.

Pretrained image towers brought without the hub (`vlcmodel.model.towers` finds them: a package, a local directory or
a state-dict file) are two more kinds, wrapped in `ProjectedTower` (the tower, its own input statistics, a new
linear projection to embed_dim):

- effnet: an EfficientNet-Lite of the `efficientnet-lite-pytorch` package (config: variant, image_size).
- timm_vit: timm's VisionTransformer under timm's parameter names (`TimmViT`; config: width, depth, heads, ...).
- hf:     a Hugging Face vision model rebuilt from its config dict (CLIP or SigLIP vision, ViT, DINOv2).
"""

from __future__ import annotations

from copy import deepcopy
from typing import Any

import torch
from torch import Tensor, nn

# name -> defaults (embed_dim, image_size), the frame encoder, and the random CLIP text model used without
# --text-tower (same sizes as the vision side for the small ones; CLIP's defaults for ViT-B/32)
ARCHITECTURES: dict[str, dict[str, Any]] = {
    "tiny": {
        "embed_dim": 64, "image_size": 64, "vision_kind": "clip",
        "vision": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4,
                   "patch_size": 16},
        "text": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4},
    },
    "vit-b32-random": {
        "embed_dim": 512, "image_size": 224, "vision_kind": "clip", "vision": {"patch_size": 32}, "text": {},
    },
    "conv": {
        "embed_dim": 64, "image_size": 64, "vision_kind": "conv",
        "vision": {"channels": [32, 64, 128, 128], "groups": 8, "grid": 4},
        "text": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4},
    },
}


def architecture(name: str) -> dict[str, Any] | None:
    """A copy of the named architecture's config, or None when `name` is not one (a hub id or a directory)."""
    arch = ARCHITECTURES.get(name)
    return deepcopy(arch) if arch is not None else None


class ConvFrameEncoder(nn.Module):
    """Per-frame conv net: [N, 3, S, S] -> [N, embed_dim]. Stride-2 3x3 convs, GroupNorm, GELU; the last map is
    average-pooled to grid x grid (a no-op at 64 px with 4 layers) and flattened, so the feature keeps the
    layout of the scene."""

    def __init__(self, embed_dim: int, image_size: int, channels: list[int], groups: int = 8, grid: int = 4) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, kernel_size=3, stride=2, padding=1), nn.GroupNorm(min(groups, c), c),
                       nn.GELU()]
            c_in = c
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.projection = nn.Linear(c_in * grid * grid, embed_dim)
        self.image_size = image_size

    def forward(self, pixel_values: Tensor) -> Tensor:
        # channels-last convolutions: measured on the CPU (oneDNN), fwd + bwd of 192 frames at 64 px take 238 ms
        # instead of 261 with the NCHW pixels the augmentation writes (GPUs prefer NHWC as well)
        x = pixel_values.contiguous(memory_format=torch.channels_last)
        return self.projection(self.pool(self.features(x)).flatten(1))


TOWER_KINDS = ("effnet", "timm_vit", "hf")  # pretrained towers (vlcmodel.model.towers), wrapped in ProjectedTower


def vision_config(arch: dict[str, Any], embed_dim: int, image_size: int) -> dict[str, Any]:
    """The stored `vision_config` of a named architecture at the chosen width and resolution."""
    if arch["vision_kind"] == "clip":
        from transformers import CLIPVisionConfig

        return CLIPVisionConfig(image_size=image_size, projection_dim=embed_dim, **arch["vision"]).to_dict()
    return {"embed_dim": embed_dim, "image_size": image_size, **arch["vision"]}


class ProjectedTower(nn.Module):
    """A pretrained image tower -> its pooled feature [N, out_dim] -> a new linear projection [N, embed_dim].

    The data path hands every frame encoder CLIP-normalised pixels; this tower maps them to its own statistics
    (one per-channel affine map, exact), so its preprocessing comes from the tower, not from CLIP's constants.
    `tower_features` is what `vlcmodel embed` stores for a frozen tower: the projection stays trainable.
    """

    def __init__(self, tower: nn.Module, pool: str, out_dim: int, embed_dim: int, image_size: int,
                 mean: list[float], std: list[float]) -> None:
        super().__init__()
        from vlcmodel.model.preprocess import CLIP_MEAN, CLIP_STD

        self.tower = tower
        self.pool = pool
        self.image_size = image_size
        self.projection = nn.Linear(out_dim, embed_dim)
        m, s, cm, cs = (torch.tensor(v, dtype=torch.float32).view(3, 1, 1) for v in (mean, std, CLIP_MEAN, CLIP_STD))
        # x_tower = (x_clip * clip_std + clip_mean - mean) / std; not saved: the config rebuilds them
        self.register_buffer("scale", cs / s, persistent=False)
        self.register_buffer("shift", (cm - m) / s, persistent=False)

    def tower_features(self, pixel_values: Tensor) -> Tensor:
        x = pixel_values * self.scale.to(pixel_values.dtype) + self.shift.to(pixel_values.dtype)
        if self.pool == "effnet":
            return self.tower.extract_features(x).mean(dim=(-2, -1))
        if self.pool == "timm_vit":
            return self.tower(x)
        out = self.tower(pixel_values=x)
        pooled = getattr(out, "pooler_output", None)
        return pooled if pooled is not None else out.last_hidden_state[:, 0]  # "cls": the normed CLS token

    def forward(self, pixel_values: Tensor) -> Tensor:
        return self.projection(self.tower_features(pixel_values))


class TimmViT(nn.Module):
    """timm's VisionTransformer (class token, pre-LN blocks, token pooling) under timm's own parameter names, so
    a timm state dict loads as it is: [N, 3, S, S] -> the final-normed class token [N, width]."""

    def __init__(self, width: int, depth: int, heads: int, patch: int, image_size: int, mlp_dim: int,
                 qkv_bias: bool = True, eps: float = 1e-6) -> None:
        super().__init__()
        if width % heads:
            raise ValueError(f"ViT width {width} is not divisible by {heads} heads")
        self.heads, self.eps = heads, eps
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, width, kernel_size=patch, stride=patch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, width))
        self.pos_embed = nn.Parameter(torch.zeros(1, (image_size // patch) ** 2 + 1, width))
        self.blocks = nn.ModuleList()
        for _ in range(depth):
            b = nn.Module()
            b.norm1, b.norm2 = nn.LayerNorm(width, eps=eps), nn.LayerNorm(width, eps=eps)
            b.attn = nn.Module()
            b.attn.qkv, b.attn.proj = nn.Linear(width, 3 * width, bias=qkv_bias), nn.Linear(width, width)
            b.mlp = nn.Module()
            b.mlp.fc1, b.mlp.fc2 = nn.Linear(width, mlp_dim), nn.Linear(mlp_dim, width)
            self.blocks.append(b)
        self.norm = nn.LayerNorm(width, eps=eps)

    def forward(self, pixel_values: Tensor) -> Tensor:
        x = self.patch_embed.proj(pixel_values).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(len(x), -1, -1).to(x.dtype), x], 1) + self.pos_embed.to(x.dtype)
        n, t, d = x.shape
        for b in self.blocks:
            q, k, v = b.attn.qkv(b.norm1(x)).view(n, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
            a = torch.nn.functional.scaled_dot_product_attention(q, k, v)
            x = x + b.attn.proj(a.transpose(1, 2).reshape(n, t, d))
            x = x + b.mlp.fc2(torch.nn.functional.gelu(b.mlp.fc1(b.norm2(x))))
        return self.norm(x)[:, 0]


def _effnet(variant: str, image_size: int) -> nn.Module:
    try:
        from efficientnet_lite_pytorch import EfficientNet
    except ImportError:
        raise ValueError("this critic's image tower needs the efficientnet-lite-pytorch package "
                         "(pip install 'vlc[towers]')") from None
    net = EfficientNet.from_name(variant, image_size=image_size)
    net._fc = nn.Identity()  # the ImageNet classifier is never used (and would get no gradient under DDP)
    return net


def _hf_vision(hf_config: dict[str, Any]) -> nn.Module:
    from transformers import AutoConfig, AutoModel

    cfg = dict(hf_config)
    cfg = AutoConfig.for_model(cfg.pop("model_type"), **cfg)
    try:
        return AutoModel.from_config(cfg, add_pooling_layer=False)  # ViT's pooler (dense + tanh) is not used
    except TypeError:
        return AutoModel.from_config(cfg)


def build_vision(kind: str, config: dict[str, Any]) -> nn.Module:
    """The frame encoder of a stored config, randomly initialised (weights are loaded afterwards, if any)."""
    if kind in TOWER_KINDS:
        if kind == "effnet":
            tower = _effnet(config["variant"], config["image_size"])
        elif kind == "timm_vit":
            tower = TimmViT(**config["vit"], image_size=int(config["image_size"]))
        else:
            tower = _hf_vision(config["hf"])
        return ProjectedTower(tower, kind, int(config["out_dim"]), int(config["embed_dim"]),
                              int(config["image_size"]), config["mean"], config["std"])
    if kind == "clip":
        from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

        return CLIPVisionModelWithProjection(CLIPVisionConfig.from_dict(config))
    if kind == "conv":
        return ConvFrameEncoder(**config)
    raise ValueError(f"unknown vision kind {kind!r}")


def frame_features(vision: nn.Module, pixels: Tensor) -> Tensor:
    """[N, 3, S, S] -> [N, D] for every kind (Hugging Face models return an output object)."""
    out = vision(pixel_values=pixels)
    return out if isinstance(out, torch.Tensor) else out.image_embeds


def stored_features(vision: nn.Module, pixels: Tensor) -> Tensor:
    """What `vlcmodel embed` stores per frame: a pretrained tower's own feature (before its new projection),
    else the frame feature itself."""
    if isinstance(vision, ProjectedTower):
        return vision.tower_features(pixels)
    return frame_features(vision, pixels)


def project_stored(vision: nn.Module, features: Tensor) -> Tensor:
    """Stored features -> frame features (the new projection of a pretrained tower; identity otherwise)."""
    return vision.projection(features) if isinstance(vision, ProjectedTower) else features


def pretrained_part(vision: nn.Module) -> nn.Module:
    """The part of a frame encoder that came with pretrained weights (a ProjectedTower's projection is new)."""
    return vision.tower if isinstance(vision, ProjectedTower) else vision
