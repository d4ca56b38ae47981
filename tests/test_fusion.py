"""Late fusion (`--fusion late`): the temporal transformer sees the frames alone and the caption gates each frame
state at the score; it keeps the causal property the RL reward relies on, and the caption still decides."""

from __future__ import annotations

import torch

from vlcmodel.checkpoint import build_critic, load_critic, save_critic


def test_late_fusion_is_causal_caption_dependent_and_round_trips(tmp_path):
    critic = build_critic("conv", image_size=32, embed_dim=32, temporal_heads=4, fusion="late", seed=0).eval()
    g = torch.Generator().manual_seed(0)
    text, frames = torch.randn(2, 32, generator=g), torch.randn(2, 6, 32, generator=g)
    with torch.no_grad():
        base = critic.score_features(text, frames)
        later = frames.clone()
        later[:, 4:] = torch.randn(2, 2, 32, generator=g)  # frames after t = 3 change
        changed = critic.score_features(text, later)
        other = critic.score_features(text.flip(0), frames)
        mask = torch.ones(2, 6, dtype=torch.bool)
        mask[1, 3:] = False  # padding never changes the valid prefix
        masked = critic.score_features(text, frames, mask)
    # the same float ops on the same prefix: the prefix scores agree to float32 rounding
    torch.testing.assert_close(changed[:, :4], base[:, :4], rtol=1e-5, atol=1e-6)
    assert (changed[:, 4:] - base[:, 4:]).abs().min() > 1e-6
    assert (other - base).abs().min() > 1e-6  # the caption decides the score
    torch.testing.assert_close(masked[1, :3], base[1, :3], rtol=1e-5, atol=1e-6)
    save_critic(critic, tmp_path / "ck")
    again = load_critic(tmp_path / "ck")
    assert again.config.fusion == "late"
    with torch.no_grad():
        torch.testing.assert_close(again.score_features(text, frames), base, rtol=0, atol=0)
