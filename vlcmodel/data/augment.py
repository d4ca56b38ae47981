"""Per-video augmentation and CLIP normalisation, batched in torch on the trainer's device.

Why here and not in the data workers: a worker's CPU time is the loader's throughput, and a GPU does this work
for free. The workers only read and decode; each sample carries its augmentation as 8 numbers (`draw_params`,
drawn from the sample's seed, so a run is deterministic per (seed, epoch, key) and resume-exact), and the
trainer applies them after the copy to the device (`augment_pixels`). On a CPU-only machine the "device" is
the CPU, and the same code runs there (the cost is counted by `benchmarks/loader.py`).

The augmentation, one parameter set per video, shared by its frames:
- crop-and-resize: a random crop of 70-100% of the area, aspect ratio 0.9-1.1, scaled back to S x S (bilinear,
  antialiased);
- brightness and contrast (p = 0.8): x -> a x + 255 b with a in [0.8, 1.2], b in [-0.2, 0.2];
- hue and saturation (p = 0.3): a rotation of the YIQ chroma plane by up to 10 degrees and a scaling of it by
  0.85-1.15.
The colour steps are linear, so they compose with each other into one 3 x 3 matrix plus an offset per video,
and the result is clamped once to [0, 255] before the normalisation.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from vlcmodel.model.preprocess import CLIP_MEAN, CLIP_STD

NUM_PARAMS = 8  # left, top, width, height (fractions of the frame), gain a, offset b, hue (rad), saturation
IDENTITY = np.array([0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0], dtype=np.float32)

CROP_SCALE, CROP_RATIO = (0.7, 1.0), (0.9, 1.1)
BRIGHTNESS, CONTRAST, P_BRIGHTNESS_CONTRAST = 0.2, 0.2, 0.8
HUE_DEGREES, SATURATION, P_HUE_SATURATION = 10.0, 0.15, 0.3

_RGB_TO_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]],
                           dtype=torch.float64)
_YIQ_TO_RGB = torch.linalg.inv(_RGB_TO_YIQ)


def draw_params(seed: int) -> np.ndarray:
    """One video's augmentation parameters (float32 [8]) from its seed (a pure function of it)."""
    rng = np.random.default_rng(seed)
    out = IDENTITY.copy()
    for _ in range(10):  # as RandomResizedCrop: up to 10 tries, else the whole frame
        area = rng.uniform(*CROP_SCALE)
        ratio = math.exp(rng.uniform(math.log(CROP_RATIO[0]), math.log(CROP_RATIO[1])))
        w, h = math.sqrt(area * ratio), math.sqrt(area / ratio)
        if w <= 1.0 and h <= 1.0:
            out[:4] = (rng.uniform(0.0, 1.0 - w), rng.uniform(0.0, 1.0 - h), w, h)
            break
    if rng.random() < P_BRIGHTNESS_CONTRAST:
        out[4] = 1.0 + rng.uniform(-CONTRAST, CONTRAST)
        out[5] = rng.uniform(-BRIGHTNESS, BRIGHTNESS)
    if rng.random() < P_HUE_SATURATION:
        out[6] = math.radians(rng.uniform(-HUE_DEGREES, HUE_DEGREES))
        out[7] = 1.0 + rng.uniform(-SATURATION, SATURATION)
    return out


def crop_box(params: np.ndarray | torch.Tensor, size: int) -> tuple[int, int, int, int]:
    """(top, left, height, width) in pixels of a video's crop in an S x S frame."""
    left, top, w, h = (float(v) for v in params[:4])
    cw, ch = max(1, min(size, round(w * size))), max(1, min(size, round(h * size)))
    x0, y0 = min(size - cw, max(0, round(left * size))), min(size - ch, max(0, round(top * size)))
    return y0, x0, ch, cw


def colour_matrices(params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[B, 8] parameters -> (M [B, 3, 3], offset [B, 3]) with rgb' = M rgb + offset, in 0-255 units."""
    p = params.to(torch.float64).cpu()
    b = p.shape[0]
    cos, sin = torch.cos(p[:, 6]) * p[:, 7], torch.sin(p[:, 6]) * p[:, 7]
    chroma = torch.zeros(b, 3, 3, dtype=torch.float64)
    chroma[:, 0, 0] = 1.0
    chroma[:, 1, 1], chroma[:, 1, 2], chroma[:, 2, 1], chroma[:, 2, 2] = cos, -sin, sin, cos
    hue_sat = _YIQ_TO_RGB @ chroma @ _RGB_TO_YIQ  # leaves greys grey
    matrix = p[:, 4, None, None] * hue_sat
    offset = 255.0 * p[:, 5, None] * hue_sat.sum(-1)  # the brightness offset, through the chroma step
    return matrix.float(), offset.float().contiguous()


def _normalisers(device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(scale, shift) [3, 1, 1]: CLIP-normalised = value(0-255) * scale - shift."""
    std = torch.tensor(CLIP_STD, device=device).view(3, 1, 1)
    return 1.0 / (255.0 * std), torch.tensor(CLIP_MEAN, device=device).view(3, 1, 1) / std


def augment_pixels(frames: torch.Tensor, params: torch.Tensor | None, batched: bool | None = None,
                   out: torch.Tensor | None = None) -> torch.Tensor:
    """uint8 [B, T, S, S, 3] (+ [B, 8] parameters) -> augmented, CLIP-normalised float [B, T, 3, S, S].

    `params` None: no augmentation, only the normalisation. Runs where `frames` are (the trainer's device):
    on a GPU one batched pass (`batched`, the default there), on a CPU video by video on uint8 where that is
    cheaper (crop-and-resize in torch's uint8 kernels, colour and normalisation fused into a few in-place passes).
    Both sample the same integer crop box; they agree to rounding (the CPU path rounds the resized frame to uint8).
    `out`: a float [B, T, 3, S, S] tensor to write into (CPU path; see `DeviceInputs` below).
    """
    b, t, s = frames.shape[0], frames.shape[1], frames.shape[2]
    x = frames.permute(0, 1, 4, 2, 3)  # [B, T, 3, S, S], a view (channels last in memory)
    scale, shift = _normalisers(frames.device)
    if out is None or out.shape != x.shape or out.device != frames.device:
        out = torch.empty(x.shape, dtype=torch.float32, device=frames.device)
    if params is None:
        out.copy_(x)
        for c, (m, sh) in enumerate(zip(scale.view(3).tolist(), shift.view(3).tolist(), strict=True)):
            out[:, :, c].mul_(m).sub_(sh)
        return out
    if batched is None:
        batched = frames.device.type != "cpu"
    matrix, offset = colour_matrices(params)
    if batched:
        return _augment_batched(x, params, matrix.to(frames.device), offset.to(frames.device), scale, shift)
    cpu_params = params.detach().cpu()
    scale_c, shift_c = scale.view(3).cpu(), shift.view(3).cpu()
    mul, sub = scale_c.tolist(), shift_c.tolist()
    lo, hi = (-shift_c).tolist(), (255.0 * scale_c - shift_c).tolist()  # 0 and 255, normalised
    for v in range(b):
        p = cpu_params[v]
        y0, x0, ch, cw = crop_box(p, s)
        video = x[v, :, :, y0:y0 + ch, x0:x0 + cw]
        if (ch, cw) != (s, s):
            video = F.interpolate(video.contiguous(memory_format=torch.channels_last), size=(s, s), mode="bilinear",
                                  antialias=True, align_corners=False)  # always upsampling: bilinear as is
        dst = out[v]
        # colour, clamp and normalisation folded per channel into scalar in-place passes (torch's fast paths:
        # broadcast tensor operands or uint8 inputs to a float multiply cost several times more on a CPU)
        if float(p[6]) != 0.0 or float(p[7]) != 1.0:  # chroma mixes the channels: the 3 x 3 matrix
            m = matrix[v] * scale_c.view(3, 1)
            flat = torch.empty(t, 3, s, s, dtype=torch.float32).copy_(video).view(t, 3, s * s)
            torch.matmul(m, flat, out=dst.view(t, 3, s * s))
            add = (offset[v] * scale_c - shift_c).tolist()
            for c in range(3):
                dst[:, c].add_(add[c]).clamp_(lo[c], hi[c])
        else:
            dst.copy_(video)
            gain, bias = float(p[4]), 255.0 * float(p[5])
            for c in range(3):
                dst[:, c].mul_(gain * mul[c]).add_(bias * mul[c] - sub[c]).clamp_(lo[c], hi[c])
    return out


def _augment_batched(x: torch.Tensor, params: torch.Tensor, matrix: torch.Tensor, offset: torch.Tensor,
                     scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """The whole batch at once (a GPU's way): one grid_sample for the crops, one batched matmul for colour."""
    b, t, _, s, _ = x.shape
    boxes = torch.tensor([crop_box(p, s) for p in params.detach().cpu()], dtype=torch.float32)  # top, left, h, w
    # the affine map of grid_sample (align_corners=False) that samples exactly F.interpolate's positions in the box
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0], theta[:, 1, 1] = boxes[:, 3] / s, boxes[:, 2] / s
    theta[:, 0, 2] = (2 * boxes[:, 1] + boxes[:, 3]) / s - 1.0
    theta[:, 1, 2] = (2 * boxes[:, 0] + boxes[:, 2]) / s - 1.0
    theta = theta.to(x.device).repeat_interleave(t, 0)
    flat = x.reshape(b * t, 3, s, s).float()
    grid = F.affine_grid(theta, [b * t, 3, s, s], align_corners=False)
    video = F.grid_sample(flat, grid, mode="bilinear", padding_mode="border", align_corners=False).view(b, t, 3, -1)
    video = torch.matmul(matrix[:, None], video) + offset[:, None, :, None]
    return video.clamp_(0.0, 255.0).view(b, t, 3, s, s).mul_(scale).sub_(shift)


def device_inputs(batch: dict[str, Any], device: torch.device, out: torch.Tensor | None = None) -> torch.Tensor:
    """What the critic's frame side eats, on `device`: stored features as they are (`vlcmodel.data.features`), or
    the uint8 frames augmented (when the batch carries parameters) and normalised there (`vlcmodel.data.augment`)."""
    if batch.get("features") is not None:
        return batch["features"].to(device, non_blocking=True)
    frames = batch["frames"].to(device, non_blocking=True)
    params = batch.get("augment")
    return augment_pixels(frames, None if params is None else params.to(device), out=out)


class DeviceInputs:
    """`device_inputs` for a training loop: on a CPU it writes every batch into one reused pixel buffer.

    Why: a batch of float pixels at 224 px is ~60 MB per 8 videos, above glibc's mmap threshold, so a fresh
    tensor per batch is fresh pages from the kernel, zero-filled and faulted in: measured here, that cost more
    than the augmentation itself. The previous batch's pixels are overwritten: a loop takes the next batch only
    after its step is done (the backward pass has used them). CUDA's caching allocator already reuses memory.
    """

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self._buffer: torch.Tensor | None = None

    def __call__(self, batch: dict[str, Any]) -> torch.Tensor:
        if self.device.type != "cpu":
            return device_inputs(batch, self.device)
        inputs = device_inputs(batch, self.device, self._buffer)
        if batch.get("features") is None:
            self._buffer = inputs
        return inputs
