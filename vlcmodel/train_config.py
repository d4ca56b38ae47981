"""Every setting of a training run, in one dataclass (saved with each checkpoint, compared on resume)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class TrainConfig:
    out: str
    shards: str | None = None
    val_shards: str | None = None
    lerobot: str | None = None
    lerobot_camera: str | None = None
    features: str | None = None  # a `vlcmodel embed` directory: train the temporal and text sides on its features
    clip: str = "tiny"
    text_tower: str | None = None
    image_size: int | None = None
    objective: str = "vlc"  # "vlc" (contrastive + sequential ranking) or "lorel"
    alpha: float = 33.0
    alpha_warmup: int = 0  # ranking weight ramps linearly from 0 to alpha over these first steps
    ranking: str = "absolute"  # "absolute": the paper's term on S; "relative": on S minus the batch's mean (losses)
    steps: int = 1000
    batch_size: int = 16
    lr: float = 1e-4
    clip_lr_mult: float = 1e-3
    weight_decay: float = 0.2
    warmup: int = 100
    grad_clip: float = 1.0
    workers: int = 2
    threads: int | None = None  # torch CPU threads of each training process (None: torch's default)
    shuffle_buffer: int = 256
    batch_sampler: str = "grouped"  # "grouped": G tasks x (S successes + F failures); "random" (vlcmodel.batching)
    group_successes: int = 2
    group_failures: int = 2
    augment: bool = True
    seed: int = 0
    save_every: int = 500
    val_every: int = 500
    val_limit: int | None = None
    log_every: int = 10
    keep: int = 2
    resume: bool = False
    log_keys: bool = False
    quiet: bool = False
    stop_at: int | None = None  # stop after this step as if interrupted (the schedule still spans `steps`)
    model_overrides: dict[str, Any] = field(default_factory=dict)
