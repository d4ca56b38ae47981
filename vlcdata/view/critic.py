"""Score the report's episodes with a trained critic: vlcmodel's scorer, imported only when --critic is given
(vlcdata itself never needs torch). The critic sees arrays; this module reads them from the stored episodes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vlcdata.core.errors import UserError
from vlcdata.view.source import DatasetView, strip_positions


def score_view(view: DatasetView, critic_dir: Path, device: str = "cpu") -> dict[str, dict[str, Any]]:
    """{episode key: {caption, steps, scores}} with S(v_1:t, c) at each of the critic's evaluation frames;
    the caption is the one `vlcmodel` evaluation picks (`ScoringCaptions` over every episode read). Episodes
    with no known caption are left out (the report says how many)."""
    from vlcmodel.model.checkpoint import load_critic
    from vlcmodel.reward.captions import ScoringCaptions
    from vlcmodel.reward.score import score_frames

    if not Path(critic_dir).is_dir():
        raise UserError(f"--critic {critic_dir}: no such checkpoint directory")
    critic = load_critic(critic_dir, device=device).eval()
    captions = ScoringCaptions(view.caption_metas)
    out: dict[str, dict[str, Any]] = {}
    for ep in view.episodes:
        text = captions.lookup(ep.meta)
        if not text:
            continue
        positions = strip_positions(ep.meta, ep.stored.num_frames, critic.config.max_frames)
        scores = score_frames(critic, ep.stored.frames(positions), text)
        steps = ep.meta.get("frame_steps") or list(range(ep.stored.num_frames))
        out[ep.meta["key"]] = {"caption": text, "positions": positions,
                               "steps": [int(steps[p]) for p in positions], "scores": [float(v) for v in scores]}
    return out
