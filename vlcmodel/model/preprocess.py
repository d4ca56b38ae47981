"""Frames -> CLIP input: resize the short side, centre-crop to S x S, CLIP mean/std normalisation."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def normalize(pixels: torch.Tensor) -> torch.Tensor:
    """float [..., 3, S, S] in [0, 1] -> CLIP-normalised."""
    mean = torch.tensor(CLIP_MEAN, dtype=pixels.dtype, device=pixels.device).view(3, 1, 1)
    std = torch.tensor(CLIP_STD, dtype=pixels.dtype, device=pixels.device).view(3, 1, 1)
    return (pixels - mean) / std


def resize_crop_uint8(frames: np.ndarray, image_size: int) -> np.ndarray:
    """uint8 [T, H, W, 3] -> uint8 [T, S, S, 3]: short side resized to S (bicubic, antialiased), centre crop."""
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be T x H x W x 3, got {frames.shape}")
    h, w = frames.shape[1:3]
    if (h, w) == (image_size, image_size):
        return frames
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
    scale = image_size / min(h, w)
    nh, nw = max(image_size, round(h * scale)), max(image_size, round(w * scale))
    if (nh, nw) != (h, w):
        x = F.interpolate(x, size=(nh, nw), mode="bicubic", align_corners=False, antialias=True)
    top, left = (nh - image_size) // 2, (nw - image_size) // 2
    x = x[..., top : top + image_size, left : left + image_size]
    return x.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()


def pixels_from_uint8(frames: torch.Tensor) -> torch.Tensor:
    """uint8 [..., S, S, 3] -> CLIP-normalised float [..., 3, S, S], on the frames' device.

    Loaders ship uint8 frames (4x less to move between processes and to the GPU than float pixels) and the
    trainer normalises them here, after the copy to the device.
    """
    x = frames.movedim(-1, -3).float().div_(255.0)
    return normalize(x)


def frames_to_pixels(frames: np.ndarray, image_size: int) -> torch.Tensor:
    """uint8 [T, H, W, 3] -> float [T, 3, S, S]: resized, centre-cropped, CLIP-normalised."""
    return pixels_from_uint8(torch.from_numpy(np.ascontiguousarray(resize_crop_uint8(frames, image_size))))
