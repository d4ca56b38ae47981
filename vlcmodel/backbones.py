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


def vision_config(arch: dict[str, Any], embed_dim: int, image_size: int) -> dict[str, Any]:
    """The stored `vision_config` of a named architecture at the chosen width and resolution."""
    if arch["vision_kind"] == "clip":
        from transformers import CLIPVisionConfig

        return CLIPVisionConfig(image_size=image_size, projection_dim=embed_dim, **arch["vision"]).to_dict()
    return {"embed_dim": embed_dim, "image_size": image_size, **arch["vision"]}


def build_vision(kind: str, config: dict[str, Any]) -> nn.Module:
    """The frame encoder of a stored config, randomly initialised (weights are loaded afterwards, if any)."""
    if kind == "clip":
        from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

        return CLIPVisionModelWithProjection(CLIPVisionConfig.from_dict(config))
    if kind == "conv":
        return ConvFrameEncoder(**config)
    raise ValueError(f"unknown vision kind {kind!r}")


def frame_features(vision: nn.Module, pixels: Tensor) -> Tensor:
    """[N, 3, S, S] -> [N, D] for either kind (Hugging Face models return an output object)."""
    out = vision(pixel_values=pixels)
    return out if isinstance(out, torch.Tensor) else out.image_embeds
