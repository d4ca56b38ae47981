"""Device-side augmentation: per-video parameters from a seed, the CPU and batched (GPU) paths, exact colour maths."""

import numpy as np
import pytest
import torch

from vlcmodel.data.augment import IDENTITY, augment_pixels, crop_box, draw_params
from vlcmodel.model.preprocess import CLIP_MEAN, CLIP_STD, pixels_from_uint8


def _gradient_frames(videos: int, size: int = 48) -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    frame = torch.stack([(yy * 3 + xx) % 256, (xx * 4) % 256, (yy * 2 + 50) % 256], -1).to(torch.uint8)
    return frame[None, None].repeat(videos, 12, 1, 1, 1)


def test_parameters_are_a_pure_function_of_the_seed_and_stay_in_their_ranges():
    params = np.stack([draw_params(seed) for seed in range(200)])
    assert np.array_equal(params, np.stack([draw_params(seed) for seed in range(200)]))
    left, top, w, h, gain, bias, hue, sat = params.T
    assert (w * h >= 0.7 - 1e-6).all() and (w * h <= 1.0).all() and (left + w <= 1.0).all() and (top + h <= 1).all()
    assert ((gain >= 0.8) & (gain <= 1.2)).all() and ((bias >= -0.2) & (bias <= 0.2)).all()
    assert (np.abs(hue) <= np.radians(10) + 1e-6).all() and ((sat >= 0.85) & (sat <= 1.15)).all()
    untouched_colour = (gain == 1.0) & (bias == 0.0)
    assert 0.1 < untouched_colour.mean() < 0.3  # p = 0.8 of brightness/contrast
    assert 0.2 < (hue != 0).mean() < 0.4  # p = 0.3 of hue/saturation
    assert crop_box(IDENTITY, 64) == (0, 0, 64, 64)


@pytest.mark.numerics
def test_no_parameters_is_exactly_the_normalisation():
    frames = _gradient_frames(2)
    assert torch.allclose(augment_pixels(frames, None), pixels_from_uint8(frames), atol=1e-6)


def test_frames_of_a_video_share_one_parameter_set_and_videos_differ():
    frames = _gradient_frames(4)
    params = torch.from_numpy(np.stack([draw_params(seed) for seed in range(4)]))
    out = augment_pixels(frames, params)
    for v in range(4):
        assert torch.equal(out[v], out[v, :1].expand_as(out[v]))
    assert not torch.equal(out[0], out[1])
    assert torch.equal(out, augment_pixels(frames, params))  # deterministic


def test_cpu_and_batched_gpu_style_paths_agree_to_rounding():
    frames = _gradient_frames(6)
    params = torch.from_numpy(np.stack([draw_params(seed) for seed in range(6)]))
    cpu = augment_pixels(frames, params, batched=False)
    batched = augment_pixels(frames, params, batched=True)
    grey_level = 1.0 / (255 * min(CLIP_STD))
    assert (cpu - batched).abs().max() <= 1.5 * grey_level  # the CPU path rounds the resized frame to uint8


def test_brightness_contrast_and_crop_are_what_the_parameters_say():
    frames = _gradient_frames(1)
    params = torch.tensor([[0.25, 0.5, 0.5, 0.5, 1.1, 0.1, 0.0, 1.0]])  # the 24 x 24 box at top 24, left 12
    assert crop_box(params[0], 48) == (24, 12, 24, 24)
    out = augment_pixels(frames, params, batched=False)
    # pixel (2y+1, 2x+1) of the 2x upsampled box sits 3/4 of the way between crop pixels (y, x) and (y+1, x+1)
    y, x = 5, 7
    src = frames[0, 0, 24 + y : 24 + y + 2, 12 + x : 12 + x + 2].float()  # [2, 2, 3]
    w = torch.tensor([0.75, 0.25])
    value = torch.einsum("i,j,ijc->c", w, w, src)
    want = ((value * 1.1 + 25.5).clamp(0, 255) / 255 - torch.tensor(CLIP_MEAN)) / torch.tensor(CLIP_STD)
    half_level = 0.5 * 1.1 / (255 * torch.tensor(CLIP_STD))  # the resized frame is rounded to uint8
    assert ((out[0, 0, :, 2 * y + 1, 2 * x + 1] - want).abs() <= half_level + 1e-5).all()


def test_hue_and_saturation_keep_greys_grey():
    grey = torch.full((1, 12, 16, 16, 3), 128, dtype=torch.uint8)
    params = torch.tensor([[0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.15, 1.15]])
    for batched in (False, True):
        assert torch.allclose(augment_pixels(grey, params, batched=batched), pixels_from_uint8(grey), atol=1e-5)
