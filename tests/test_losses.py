"""Objectives against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vlcmodel.train import losses
from vlcmodel.train.metrics import auroc


def lse(*xs: float) -> float:
    return math.log(sum(math.exp(x) for x in xs))


def test_contrastive_with_a_failure_as_extra_negative_video():
    logits = torch.tensor([[2.0, 0.0, 1.0], [0.0, 3.0, 1.0]])  # 2 captions x 3 videos; video 2 is a failure
    positive = torch.tensor([0, 1, -1])
    t2v = [-(2 - lse(2, 0, 1)), -(3 - lse(0, 3, 1))]  # the failure is in every caption's denominator
    v2t = [-(2 - lse(2, 0)), -(3 - lse(0, 3))]  # the failure is never a row or a target
    expected = 0.5 * (sum(t2v) / 2 + sum(v2t) / 2)
    assert losses.contrastive_loss(logits, positive).item() == pytest.approx(expected, rel=1e-6)


def test_contrastive_videos_sharing_a_caption_are_not_each_others_negatives():
    logits = torch.tensor([[1.0, 2.0, 0.0]])
    positive = torch.tensor([0, 0, -1])
    t2v = [-(1 - lse(1, 0)), -(2 - lse(2, 0))]
    expected = 0.5 * (sum(t2v) / 2 + 0.0)  # one caption: video->text is certain
    assert losses.contrastive_loss(logits, positive).item() == pytest.approx(expected, rel=1e-6)


def test_sequential_ranking_hand_values_and_padding_mask():
    paired = torch.tensor([[1.0, 0.5, 0.7, 0.2], [0.0, 1.0, 2.0, 3.0]])
    full = torch.ones(2, 4, dtype=torch.bool)
    # video 0 drops 0.5 (t=0->1) and 0.5 (t=2->3); video 1 never drops; N = 2 videos
    assert losses.sequential_ranking_loss(paired, full, alpha=2.0).item() == pytest.approx(2.0 * 1.0 / 2)
    padded = full.clone()
    padded[0, 3] = False  # the last drop is into a padded frame: ignored
    assert losses.sequential_ranking_loss(paired, padded, alpha=2.0).item() == pytest.approx(2.0 * 0.5 / 2)
    assert losses.sequential_ranking_loss(paired, full, alpha=0.0).item() == 0.0


def test_final_scores_take_last_valid_frame_and_temperature_is_clamped():
    scores = torch.arange(2 * 2 * 4, dtype=torch.float).view(2, 2, 4)  # [C, V, T]
    mask = torch.tensor([[True, True, False, False], [True, True, True, True]])
    assert losses.final_scores(scores, mask).tolist() == [[1.0, 7.0], [9.0, 15.0]]
    assert losses.temperature(torch.tensor(math.log(1000.0))).item() == pytest.approx(100.0)
    assert losses.temperature(torch.tensor(0.0)).item() == pytest.approx(1.0)


def test_vlc_loss_is_contrastive_on_scaled_final_scores_plus_ranking_on_paired_rows():
    scores = torch.tensor([[[0.0, 1.0], [0.5, 0.2]], [[0.3, 0.1], [0.0, 2.0]]])  # [C=2, V=2, T=2]
    mask = torch.ones(2, 2, dtype=torch.bool)
    positive = torch.tensor([0, 1])
    scale = torch.tensor(math.log(2.0))
    out = losses.vlc_loss(scores, scale, mask, positive, alpha=10.0)
    logits = torch.tensor([[1.0, 0.2], [0.1, 2.0]]) * 2.0
    ce = losses.contrastive_loss(logits, positive).item()
    rank = 10.0 * (0.0 + 0.0) / 2  # paired rows [0, 1] and [0, 2] never drop
    assert out["loss"].item() == pytest.approx(ce + rank, rel=1e-6)
    worse = losses.vlc_loss(scores.flip(-1), scale, mask, positive, alpha=10.0)  # paired rows now drop by 1 and 2
    assert worse["rank"].item() == pytest.approx(10.0 * 3.0 / 2)


def test_lorel_binary_classification_hand_values():
    pos = torch.tensor([0.0, 2.0])
    rev = torch.tensor([0.0, -1.0])
    cross = torch.tensor([[0.0, 1.0], [0.5, 2.0]])  # caption 0 with video 1, caption 1 with video 0 are negatives
    positive = torch.tensor([0, 1])

    def bce(x: float, y: float) -> float:
        p = 1 / (1 + math.exp(-x))
        return -(y * math.log(p) + (1 - y) * math.log(1 - p))

    expected = ((bce(0, 1) + bce(2, 1)) / 2 + (bce(0, 0) + bce(-1, 0)) / 2 + (bce(1.0, 0) + bce(0.5, 0)) / 2) / 3
    assert losses.lorel_loss(pos, rev, cross, positive)["loss"].item() == pytest.approx(expected, rel=1e-6)
    first_last, reversed_ = losses.lorel_pairs(torch.tensor([[True, True, True, False]]))
    assert first_last.tolist() == [[0, 2]] and reversed_.tolist() == [[2, 0]]


def test_auroc_hand_value_with_ties():
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1], bool)) == pytest.approx(0.75)
    assert auroc(np.array([1.0, 1.0]), np.array([0, 1], bool)) == pytest.approx(0.5)


def test_relative_ranking_cancels_a_position_only_score_and_ranks_the_lead_over_the_batch():
    ramp = torch.arange(3, dtype=torch.float)  # a score that rises with t whatever the video
    scores = ramp.expand(1, 3, 3).clone()  # [C=1, V=3, T=3]: video 0 is the caption's success
    mask = torch.ones(3, 3, dtype=torch.bool)
    positive = torch.tensor([0, -1, -1])
    assert losses.relative_curves(scores, mask, positive).tolist() == [[0.0, 0.0, 0.0]]
    # the success leads the two others by 1.0 at t=0, then 0.5, then 2.0: one drop of 0.5
    scores[0, 0] += torch.tensor([1.0, 0.5, 2.0])
    assert losses.relative_curves(scores, mask, positive).tolist() == [[1.0, 0.5, 2.0]]
    absolute = losses.vlc_loss(scores, torch.tensor(0.0), mask, positive, alpha=2.0)
    relative = losses.vlc_loss(scores, torch.tensor(0.0), mask, positive, alpha=2.0, ranking="relative")
    assert absolute["rank"].item() == 0.0  # 1.0, 1.5, 4.0 never drops: the ramp hides the lost lead
    assert relative["rank"].item() == pytest.approx(2.0 * 0.5 / 1)
    # a padded frame of another video leaves the baseline at that t to the valid ones
    mask[1, 2] = False
    scores[0, 1, 2] = 100.0
    assert losses.relative_curves(scores, mask, positive)[0, 2].item() == pytest.approx(4.0 - 2.0)
