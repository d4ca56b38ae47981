"""`--freeze-text`: the pretrained text encoder gets no gradient and runs once per distinct caption."""

from __future__ import annotations

import pytest
import torch
from numerics import assert_fp32_close

from vlcdata.sources.toy import write_toy_dataset
from vlcmodel.model.checkpoint import build_critic, load_critic
from vlcmodel.train.loop import TrainConfig, train

CAPTIONS = ["push the puck left", "open the drawer", "push the puck left"]


def _encoder_calls(critic) -> list[int]:
    calls = []
    critic.frozen_text_part().register_forward_hook(lambda module, args, out: calls.append(1))
    return calls


@pytest.mark.numerics
def test_frozen_minilm_encodes_each_caption_once_and_matches_the_unfrozen_encoder():
    critic = build_critic("tiny", text_tower="minilm", image_size=32, seed=0)
    critic.eval()
    with torch.no_grad():
        expected = critic.encode_text(CAPTIONS)
    critic.train()  # dropout on: the cache is filled in eval mode all the same
    critic.freeze_text_encoder()
    calls = _encoder_calls(critic)
    first = critic.encode_text(CAPTIONS)
    again = critic.encode_text(list(reversed(CAPTIONS)))
    assert len(calls) == 1  # one encoder pass for the two distinct captions, none for the repeat
    # the cache was filled by one encoder pass over a batch of other shape (2 distinct captions, padded to the
    # longer): MiniLM's 6 layers of width 384 (MLP 1536 terms) in fp32, at the embeddings' scale
    assert_fp32_close(first.detach(), expected, terms=1536, depth=6 * 6 + 3)
    torch.testing.assert_close(again, first.flip(0), atol=0, rtol=0)
    assert critic.frozen_text_part().training  # the encoder's mode is given back
    assert not any(p.requires_grad for p in critic.frozen_text_part().parameters())
    first.sum().backward()  # the new projection still learns
    assert critic.text.projection.weight.grad is not None and critic.text.projection.weight.grad.abs().sum() > 0


def test_a_full_caption_cache_starts_again_with_the_batch_it_was_given(monkeypatch):
    from vlcmodel.model import critic as model

    critic = build_critic("tiny", text_tower="minilm", image_size=32, seed=0)
    critic.freeze_text_encoder()
    first = critic.encode_text(CAPTIONS[:2])
    monkeypatch.setattr(model, "TEXT_CACHE_ENTRIES", 2)
    both = critic.encode_text(["a third caption", CAPTIONS[0]])  # over the bound: cleared, both encoded
    assert set(critic._text_cache) == {"a third caption", CAPTIONS[0]}
    assert_fp32_close(both[1].detach(), first[0].detach(), terms=1536, depth=6 * 6 + 3)  # as above


def test_training_with_freeze_text_leaves_the_encoder_as_it_was_and_trains_the_rest(tmp_path):
    write_toy_dataset(tmp_path / "ds", episodes=12, shards=2, seed=0)
    before = build_critic("tiny", text_tower="minilm", image_size=32, seed=0)
    train(TrainConfig(out=str(tmp_path / "run"), shards=f"{tmp_path}/ds/train-*.tar", clip="tiny",
                      text_tower="minilm", image_size=32, batch_size=6, steps=4, warmup=1, lr=1e-2, clip_lr_mult=1.0,
                      workers=0, shuffle_buffer=8, save_every=4, val_every=100, log_every=1, quiet=True,
                      augment=False, freeze_text=True, seed=0))
    after = load_critic(tmp_path / "run" / "best")
    enc_before, enc_after = before.frozen_text_part().state_dict(), after.frozen_text_part().state_dict()
    assert all(torch.equal(enc_before[k], enc_after[k]) for k in enc_before)  # lr x 1.0, yet not moved
    assert not torch.equal(before.text.projection.weight, after.text.projection.weight)
    assert not torch.equal(before.head.weight, after.head.weight)
