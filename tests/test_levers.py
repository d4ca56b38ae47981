"""Levers of transfer (issue 22). Late fusion (`--fusion late`): the temporal transformer sees the frames alone
and the caption gates each frame state at the score; it keeps the causal property the RL reward relies on, and
the caption still decides. Video rewinding (`--rewind`): successes played forward and back become failures."""

from __future__ import annotations

from pathlib import Path

import torch

from vlcmodel.model.checkpoint import build_critic, load_critic, save_critic
from vlcmodel.train.paraphrase import load_paraphrases, paraphrase
from vlcmodel.train.rewind import rewind_batch, rewind_indices

PARAPHRASES = Path(__file__).resolve().parents[1] / "manifests" / "metaworld_paraphrases.json"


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


def test_text_words_start_as_the_sentence_feature_learn_per_word_and_round_trip(tmp_path):
    plain = build_critic("conv", image_size=32, embed_dim=32, temporal_heads=4, text_tower="minilm", seed=0).eval()
    words = build_critic("conv", image_size=32, embed_dim=32, temporal_heads=4, text_tower="minilm", text_words=True,
                         seed=0).eval()
    captions = ["Open a door with a revolving joint", "Close a door with a revolving joint"]
    with torch.no_grad():  # zero word vectors at the start: the same seed gives the same feature, bit for bit
        torch.testing.assert_close(words.encode_text(captions), plain.encode_text(captions), rtol=0, atol=0)
    # one word's vector moves only the captions that contain that word, by its share of the caption's words
    (open_id,) = words.tokenizer("open", add_special_tokens=False)["input_ids"]
    with torch.no_grad():
        words.words.weight[open_id] = 7.0
        moved = words.encode_text(captions) - plain.encode_text(captions)
    n_words = len(words.tokenizer(captions[0], add_special_tokens=False)["input_ids"])
    torch.testing.assert_close(moved[0], torch.full((32,), 7.0 / n_words), rtol=1e-6, atol=1e-6)
    assert moved[1].abs().max() == 0
    # the frozen-text path (cached sentence features) adds the same word vectors
    words.freeze_text_encoder()
    with torch.no_grad():
        torch.testing.assert_close(words.encode_text(captions) - plain.encode_text(captions), moved,
                                   rtol=1e-6, atol=1e-6)
    loss = words.encode_text(captions).sum()
    loss.backward()
    assert words.words.weight.grad[open_id].abs().min() > 0  # the word vectors train while the encoder is frozen
    save_critic(words, tmp_path / "ck")
    again = load_critic(tmp_path / "ck").eval()
    assert again.config.text_words
    with torch.no_grad():
        torch.testing.assert_close(again.encode_text(captions), words.encode_text(captions), rtol=0, atol=0)


def test_rewind_indices_go_forward_then_back_and_keep_padding():
    assert rewind_indices(6, 3, 8) == [0, 1, 2, 3, 2, 1, 6, 7]
    assert rewind_indices(6, 1, 6) == [0, 1, 0, 0, 0, 0]  # back at the start, held there
    assert rewind_indices(3, 1, 3) == [0, 1, 0]


def test_rewind_batch_appends_rewound_successes_as_uncaptioned_failures():
    feats = torch.arange(4 * 5, dtype=torch.float32).view(4, 5, 1).expand(4, 5, 3).clone()
    mask = torch.ones(4, 5, dtype=torch.bool)
    mask[2, 2:] = False  # too short to rewind
    captions = ["a", None, "c", "d"]
    success = torch.tensor([True, False, True, False])
    g = torch.Generator().manual_seed(0)
    out, m, caps, ok = rewind_batch(feats, mask, captions, success, rate=1.0, generator=g)
    assert out.shape == (5, 5, 3) and caps == ["a", None, "c", "d", None]
    assert ok.tolist() == [True, False, True, False, False]
    rewound = out[4, :, 0].tolist()
    k = int(max(rewound))  # video 0 holds frames 0..4: the rewound copy peaks at its turning point
    assert 1 <= k <= 3 and rewound == [float(i) for i in rewind_indices(5, k, 5)]
    assert torch.equal(m[4], mask[0]) and torch.equal(out[:4], feats)
    same = rewind_batch(feats, mask, captions, success, rate=0.0)
    assert same[0] is feats


def test_paraphrases_cover_mw40_only_never_an_mw10_caption_and_draw_from_the_task():
    from vlcdata.sim.metaworld import caption, task_catalog

    table = load_paraphrases(PARAPHRASES)
    cat = task_catalog()
    mw10 = {caption(t) for t in cat["splits"]["mw10"]}
    assert set(table) == {caption(t) for t in cat["splits"]["mw40"]}
    assert all(len(v) >= 4 and not mw10 & set(v) for v in table.values())
    door = caption("door-close-v3")
    drawn = paraphrase([door] * 200 + [None, "unlisted"], table, torch.Generator().manual_seed(0))
    assert drawn[-2:] == [None, "unlisted"] and set(drawn[:-2]) == set(table[door])  # all 4 drawn in 200
