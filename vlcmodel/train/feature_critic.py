"""Training on stored frame features (`vlcmodel.data.features`): the critic as the objective sees it then.

Why: the paper fine-tunes CLIP's image tower with a 1e-3 learning-rate multiplier, so it barely moves; training
the temporal transformer and the text side on features encoded once skips the image tower at every step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import Tensor, nn

from vlcdata.core.errors import UserError
from vlcmodel.data.features import ENCODER_DIR, read_manifest, verify
from vlcmodel.model.backbones import ProjectedTower, pretrained_part, project_stored


class FeatureCritic(nn.Module):
    """The critic as the objective sees it when frames come as stored features: its image tower is skipped.

    It holds the full critic (whose frozen tower is saved with it, so checkpoints score pixels as before) and
    hands `encode_frames` the features as they are, or through the new projection of a pretrained tower
    (`backbones.ProjectedTower`: the tower is frozen, its projection trains).
    """

    def __init__(self, critic: nn.Module) -> None:
        super().__init__()
        self.critic = critic
        for p in pretrained_part(critic.vision).parameters():
            p.requires_grad_(False)

    @property
    def logit_scale(self) -> Tensor:
        return self.critic.logit_scale

    def encode_frames(self, features: Tensor) -> Tensor:
        vision = self.critic.vision
        width = vision.projection.in_features if isinstance(vision, ProjectedTower) else self.critic.config.embed_dim
        if features.shape[-1] != width:
            raise ValueError(f"features of width {features.shape[-1]}, the critic's tower gives {width}")
        return project_stored(vision, features)

    def encode_text(self, captions: list[str]) -> Tensor:
        return self.critic.encode_text(captions)

    def score_matrix(self, *args: Any, **kwargs: Any) -> Tensor:
        return self.critic.score_matrix(*args, **kwargs)

    def score_features(self, *args: Any, **kwargs: Any) -> Tensor:
        return self.critic.score_features(*args, **kwargs)


def critic_for_features(root: str | Path, text_tower: str | None, seed: int, overrides: dict[str, Any]) -> Any:
    """A new critic for frozen-feature training: the encoder's image tower (frozen), a fresh temporal side and
    text side (`build_critic`, as a pixel run would start them)."""
    from vlcmodel.model.checkpoint import build_critic, load_critic

    manifest = read_manifest(root)
    verify(root, manifest)
    encoder = load_critic(Path(root) / ENCODER_DIR)
    cfg = encoder.config
    overrides = {**overrides, "embed_dim": cfg.embed_dim, "image_size": cfg.image_size}
    if cfg.vision_kind == "clip" and cfg.pretrained_vision:
        overrides.pop("embed_dim"), overrides.pop("image_size")  # a pretrained CLIP fixes both
    if cfg.vision_kind in ("hf", "timm_vit"):
        overrides.pop("image_size")  # a ViT tower's position embeddings fix it
    critic = build_critic(cfg.clip, text_tower=text_tower, seed=seed, **overrides)
    try:  # a pretrained tower's projection stays as this seed initialised it: it is trained on the features
        pretrained_part(critic.vision).load_state_dict(pretrained_part(encoder.vision).state_dict(), strict=True)
    except RuntimeError as exc:
        raise UserError(f"--features {root}: its encoder's image tower does not fit --clip {cfg.clip} "
                        f"({str(exc).splitlines()[0]})") from None
    critic.config.pretrained_vision = True
    return critic
