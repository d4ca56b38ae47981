"""`--caption-negatives K` (issue 22): each batch caption's K nearest captions seen so far join the video->text
softmax as rows without videos; the bank of seen captions survives a resume."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from vlcdata.sources.toy import write_toy_dataset
from vlcmodel.data.embed import embed
from vlcmodel.model.checkpoint import build_critic, save_critic
from vlcmodel.train import losses
from vlcmodel.train.caption_negatives import CaptionBank, nearest_captions
from vlcmodel.train.loop import TrainConfig, train
from vlcmodel.train.objective import Objective
from vlcmodel.train.rundir import checkpoint_dirs


def test_nearest_captions_are_the_most_similar_others_once_each_in_batch_order():
    bank = ["open drawer", "close drawer", "kick ball", "press button"]
    feats = torch.tensor([[1.0, 0.0, 0.0], [0.9, 0.1, 0.0], [0.0, 1.0, 0.0], [0.1, 0.0, 1.0]])
    # "open drawer"'s nearest other is "close drawer"; "press button"'s is "close drawer" too, which is taken once
    got = nearest_captions(feats[[0, 3]], feats, bank, {"open drawer", "press button"}, k=1)
    assert got == ["close drawer"]
    assert nearest_captions(feats[[0, 3]], feats, bank, {"open drawer", "press button"}, k=2) == ["close drawer",
                                                                                                  "kick ball"]
    assert nearest_captions(feats[[0]], feats, bank, {"open drawer"}, k=0) == []
    b = CaptionBank(["a", "b"])
    b.add(["b", "c", "a"])
    assert b.captions == ["a", "b", "c"]


def test_negatives_enter_only_the_video_to_text_softmax():
    critic = build_critic("conv", image_size=32, embed_dim=32, temporal_heads=4, text_tower="minilm", seed=0).eval()
    bank = ["Push the block to the left target", "Push the block to the right target", "Kick a soccer into the goal"]
    g = torch.Generator().manual_seed(0)
    pixels, mask = torch.randn(3, 4, 3, 32, 32, generator=g), torch.ones(3, 4, dtype=torch.bool)
    captions = ["Push the block to the left target", "Kick a soccer into the goal", None]
    success = torch.tensor([True, True, False])
    with torch.no_grad():
        plain = Objective(critic, "vlc", 0.0)(pixels, mask, captions, success)
        hard = Objective(critic, "vlc", 0.0, caption_negatives=1, bank=bank)(pixels, mask, captions, success)
        feats = critic.encode_text(bank)
        cos = torch.nn.functional.normalize(feats, dim=-1) @ torch.nn.functional.normalize(feats, dim=-1).t()
        # the one bank caption outside the batch is every batch caption's nearest other: it is the negative
        assert nearest_captions(feats[[0, 2]], feats, bank, {bank[0], bank[2]}, 1) == [bank[1]]
        assert cos[0, 1] > cos[0, 2]  # MiniLM: "left target" sits nearer "right target" than the soccer caption
        text = critic.encode_text(captions[:2] + [bank[1]])
        scores = critic.score_matrix(text, critic.encode_frames(pixels), mask)
        logits = losses.final_scores(scores, mask) * losses.temperature(critic.logit_scale)  # [3, V]
        positive = torch.tensor([0, 1, -1])
        t2v_rows = logits[:2]  # the extra caption has no video: no text->video term of its own
        t2v = -(t2v_rows[[0, 1], [0, 1]] - t2v_rows.logsumexp(1))
        v2t = -(logits[[0, 1], [0, 1]] - logits[:, :2].t().logsumexp(1))  # all 3 captions in the denominator
        expected = 0.5 * (t2v.mean() + v2t.mean())
        two = losses.contrastive_loss(logits[:2], positive)
    torch.testing.assert_close(hard["ce"], expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(plain["ce"], two, rtol=1e-5, atol=1e-6)
    assert hard["ce"] > plain["ce"]  # one more caption in each video's softmax: the loss can only grow


def test_lorel_refuses_caption_negatives():
    critic = build_critic("conv", image_size=32, embed_dim=32, temporal_heads=4, seed=0)
    with pytest.raises(Exception, match="caption-negatives"):
        Objective(critic, "lorel", 0.0, caption_negatives=2)


def test_a_resumed_run_keeps_the_bank_and_matches_the_uninterrupted_one(tmp_path):
    shards = write_toy_dataset(tmp_path / "train", episodes=24, shards=3, size=32, seed=0)
    assert shards
    encoder = build_critic("conv", image_size=32, embed_dim=32, seed=3)
    save_critic(encoder, tmp_path / "encoder")
    embed(f"{tmp_path}/train/train-*.tar", tmp_path / "f", critic_dir=str(tmp_path / "encoder"), quiet=True)

    def cfg(out, **kw):
        return TrainConfig(out=str(out), features=str(tmp_path / "f"), text_tower="minilm", freeze_text=True,
                           caption_negatives=1, batch_size=8, steps=6, warmup=2, lr=1e-3, workers=0,
                           shuffle_buffer=8, save_every=3, val_every=1000, log_every=1, quiet=True, seed=0, **kw)

    train(cfg(tmp_path / "full"))
    train(cfg(tmp_path / "cut", stop_at=3))
    cut = json.loads((checkpoint_dirs(tmp_path / "cut")[-1] / "trainer_state.json").read_text())
    assert cut["caption_bank"] and set(cut["caption_bank"]) <= {
        "Push the block to the left target", "Push the block to the right target",
        "Push the block to the top target", "Push the block to the bottom target"}
    train(cfg(tmp_path / "cut", resume=True))
    a = load_file(str(checkpoint_dirs(tmp_path / "full")[-1] / "critic" / "model.safetensors"))
    b = load_file(str(checkpoint_dirs(tmp_path / "cut")[-1] / "critic" / "model.safetensors"))
    for k in a:  # the same computations in the same order on the same machine: resume is exact
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    off = TrainConfig(**{**cfg(tmp_path / "off").__dict__, "caption_negatives": 0})
    train(off)
    c = load_file(str(checkpoint_dirs(tmp_path / "off")[-1] / "critic" / "model.safetensors"))
    assert not torch.equal(a["head.weight"], c["head.weight"])  # the negatives changed what was learned
