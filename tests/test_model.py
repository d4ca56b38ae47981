"""The critic: causal prefix equality, score matrix, checkpoints, pretrained-CLIP initialisation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from numerics import assert_fp32_close, temporal_reductions

from vlcmodel.model.checkpoint import build_critic, load_critic, save_critic
from vlcmodel.model.preprocess import CLIP_MEAN, frames_to_pixels
from vlcmodel.train.config import TrainConfig
from vlcmodel.train.optim import param_groups

CAPTIONS = ["Open the drawer", "Push the block to the left target"]


@pytest.fixture(scope="module")
def critic():
    critic = build_critic("tiny", image_size=32).eval()
    torch.nn.init.normal_(critic.head.weight, std=0.5)  # the head starts at zero; give it a trained-like state
    return critic


@pytest.mark.numerics
@torch.no_grad()
def test_score_at_t_equals_score_of_the_video_cut_at_t(critic):
    torch.manual_seed(0)
    frames = critic.encode_frames(torch.randn(2, 12, 3, 32, 32))
    text = critic.encode_text(CAPTIONS)
    full = critic.score_features(text, frames)
    assert full.shape == (2, 12)
    for t in range(1, 13):  # the reference implementation re-runs every prefix: one pass must give the same
        prefix = critic.score_features(text, frames[:, :t])
        # a shorter sequence: other attention shapes, other summation orders (fp32 bound of the temporal part)
        assert_fp32_close(prefix, full[:, :t], **temporal_reductions(critic), scale=float(full.abs().max()))
    # padded frames (mask False) change nothing at valid positions
    mask = torch.ones(2, 12, dtype=torch.bool)
    mask[0, 7:] = False
    noisy = frames.clone()
    noisy[0, 7:] = torch.randn_like(noisy[0, 7:])
    assert_fp32_close(critic.score_features(text, noisy, mask)[0, :7], full[0, :7], **temporal_reductions(critic),
                      scale=float(full.abs().max()))
    # ... and the scores depend on the caption and on the frames
    assert not torch.allclose(full[0], critic.score_features(text.flip(0), frames)[0])


@pytest.mark.numerics
@torch.no_grad()
def test_score_matrix_matches_paired_rows(critic):
    frames = critic.encode_frames(torch.randn(3, 12, 3, 32, 32))
    text = critic.encode_text(CAPTIONS)
    m = critic.score_matrix(text, frames)
    assert m.shape == (2, 3, 12)
    for c in range(2):
        # all captions in one pass vs one caption at a time: the same sums in other GEMM shapes
        assert_fp32_close(m[c], critic.score_features(text[c].expand(3, -1), frames), **temporal_reductions(critic),
                          scale=float(m.abs().max()))


def test_frames_to_pixels_resizes_crops_and_normalises():
    frame = np.empty((2, 48, 64, 3), dtype=np.uint8)
    frame[:] = np.round(np.array(CLIP_MEAN) * 255).astype(np.uint8)
    px = frames_to_pixels(frame, 32)
    assert px.shape == (2, 3, 32, 32) and px.dtype == torch.float32
    assert px.abs().max() < 0.02  # the CLIP mean maps to ~0


@pytest.mark.numerics
@torch.no_grad()
def test_checkpoint_round_trip_is_exact_and_pickle_free(critic, tmp_path):
    save_critic(critic, tmp_path / "ck", extra={"step": 7})
    files = {p.name for p in (tmp_path / "ck").iterdir()}
    assert {"model.safetensors", "config.json"} <= files
    assert not any(f.endswith((".bin", ".pt", ".pth", ".pkl")) for f in files)
    again = load_critic(tmp_path / "ck")
    px = torch.randn(1, 12, 3, 32, 32)
    a = critic.score_features(critic.encode_text(CAPTIONS[:1]), critic.encode_frames(px))
    b = again.score_features(again.encode_text(CAPTIONS[:1]), again.encode_frames(px))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert again.config.to_dict() == json.loads(json.dumps(critic.config.to_dict())) and again.image_size == 32


def test_minilm_text_tower_is_pretrained_and_gets_the_small_learning_rate():
    critic = build_critic("tiny", image_size=32, text_tower="minilm")
    assert critic.config.text_kind == "hf" and critic.config.pretrained_text
    with torch.no_grad():
        feats = torch.nn.functional.normalize(critic.encode_text(["Open the drawer", "Open the drawer",
                                                                   "Close the window"]), dim=-1)
    assert feats.shape == (3, 64)
    assert feats[0] @ feats[1] > 0.999 > feats[0] @ feats[2]
    groups = {g["name"]: g for g in param_groups(critic, TrainConfig(out="x", lr=1e-4))}
    pre = sum(p.numel() for name, g in groups.items() if name.startswith("pretrained") for p in g["params"])
    assert pre == sum(p.numel() for p in critic.text.encoder.parameters())
    assert all(g["lr"] == pytest.approx(1e-7) for n, g in groups.items() if n.startswith("pretrained"))
    assert all(g["lr"] == pytest.approx(1e-4) for n, g in groups.items() if n.startswith("new"))
    assert all(g["weight_decay"] == 0.0 for n, g in groups.items() if n.endswith("no_decay"))


def test_pretrained_clip_directory_initialises_temporal_blocks_from_text_blocks(tmp_path):
    """The real `--clip DIR` path, offline: a small CLIP saved with save_pretrained plays the hub checkpoint."""
    from transformers import AutoTokenizer, CLIPConfig, CLIPModel

    from vlcmodel.model.text import minilm_dir

    tok = AutoTokenizer.from_pretrained(str(minilm_dir()))
    cfg = CLIPConfig(
        text_config=dict(vocab_size=len(tok), hidden_size=64, intermediate_size=256, num_hidden_layers=5,
                         num_attention_heads=8, max_position_embeddings=32, eos_token_id=tok.sep_token_id,
                         pad_token_id=0),
        vision_config=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                           image_size=32, patch_size=16),
        projection_dim=64,
    )
    CLIPModel(cfg).save_pretrained(tmp_path / "clip")
    tok.save_pretrained(tmp_path / "clip")
    critic = build_critic(str(tmp_path / "clip"))
    assert critic.config.pretrained_vision and critic.image_size == 32
    clip = CLIPModel.from_pretrained(tmp_path / "clip")
    for block, layer in zip(critic.blocks, clip.text_model.encoder.layers[:4], strict=True):
        torch.testing.assert_close(block.mlp.fc1.weight, layer.mlp.fc1.weight)
        torch.testing.assert_close(block.self_attn.q_proj.weight, layer.self_attn.q_proj.weight)
    torch.testing.assert_close(critic.vision.visual_projection.weight, clip.visual_projection.weight)
    groups = {g["name"]: g for g in param_groups(critic, TrainConfig(out="x"))}
    new_params = {id(p) for n, g in groups.items() if n.startswith("new") for p in g["params"]}
    assert id(critic.blocks[0].mlp.fc1.weight) in new_params  # temporal layers train at the full rate
    assert id(critic.vision.visual_projection.weight) not in new_params


@pytest.mark.parametrize("name,kind", [("tiny", "clip"), ("conv", "conv")])
def test_named_architectures_build_save_and_load_through_one_path(name, kind, tmp_path):
    critic = build_critic(name, image_size=32).eval()
    torch.nn.init.normal_(critic.head.weight, std=0.5)
    assert critic.config.vision_kind == kind and critic.image_size == 32
    save_critic(critic, tmp_path / name)
    stored = json.loads((tmp_path / name / "config.json").read_text())["critic"]
    assert stored["vision_kind"] == kind and stored["vision_config"]["image_size"] == 32
    again = load_critic(tmp_path / name)
    px = torch.randn(2, 12, 3, 32, 32)
    with torch.no_grad():
        a = critic.score_features(critic.encode_text(CAPTIONS), critic.encode_frames(px))
        b = again.score_features(again.encode_text(CAPTIONS), again.encode_frames(px))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert type(again.vision) is type(critic.vision)


def test_conv_frame_encoder_keeps_the_layout_of_the_scene():
    critic = build_critic("conv", image_size=64).eval()
    frame = torch.zeros(1, 3, 64, 64)
    left, right = frame.clone(), frame.clone()
    left[..., 20:28, 4:12] = 2.0  # the same patch at two places of the frame
    right[..., 20:28, 52:60] = 2.0
    with torch.no_grad():
        feats = critic.encode_frames(torch.stack([left, right], 1))[0]  # [2 frames, D]
    assert feats.shape == (2, 64)
    assert not torch.allclose(feats[0], feats[1], atol=1e-3)


@pytest.mark.numerics
@torch.no_grad()
def test_first_last_conditioning_scores_the_first_and_the_current_frame_only():
    critic = build_critic("tiny", image_size=32, frame_conditioning="first_last").eval()
    torch.nn.init.normal_(critic.head.weight, std=0.5)
    frames = critic.encode_frames(torch.randn(1, 6, 3, 32, 32))
    text = critic.encode_text(CAPTIONS[:1])
    full = critic.score_features(text, frames)
    for t in range(6):
        pair = critic.score_features(text, frames[:, [0, t]])[:, -1]
        assert_fp32_close(full[:, t], pair, **temporal_reductions(critic), scale=float(full.abs().max()))
    changed = frames.clone()
    changed[:, 2] = torch.randn_like(changed[:, 2])
    assert_fp32_close(critic.score_features(text, changed)[:, 4], full[:, 4], **temporal_reductions(critic),
                      scale=float(full.abs().max()))
