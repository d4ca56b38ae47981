"""Every setting of a training run, declared once: default, help and bounds live here; `vlcmodel train`'s
options are derived from them (`vlcdata.core.settings`). Saved with each checkpoint; `--resume` compares it.

Imports nothing heavy, so building the CLI does not load torch.
"""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, fields
from typing import Any

from vlcdata.core.settings import setting

# Settings a resumed run may change: they say how the run is carried out, not what it computes.
#   steps     extends (or shortens) the run; the cosine schedule then spans the new total from the resumed step on
#   workers   DataLoader processes; with another count the data stream resumes only approximately (a warning says so)
#   threads   torch CPU threads: speed only (float reductions may round differently in the last bit)
#   quiet, log_every, log_keys, save_every, keep, stop_at   what is printed, logged or checkpointed, and when
#   max_bad   only whether the run gives up on bad data, not what it learns from the good
#   device    where the run continues (a run started on a GPU may finish on a CPU); the last bits may differ
#   out, resume   where the run lives (a moved run directory still resumes) and the request to resume itself
RESUMABLE_CHANGES = ("steps", "workers", "threads", "device", "quiet", "log_every", "log_keys", "save_every", "keep",
                     "stop_at", "max_bad", "out", "resume")


@dataclass(kw_only=True)
class TrainConfig:
    out: str = setting(help="Run directory (checkpoints/, best/, metrics.jsonl).")
    shards: str | None = setting(None, "Training shards: glob, brace list or URLs ('::' joins).")
    val_shards: str | None = setting(None, "Validation shards (video->text CE, AUROC).")
    lerobot: str | None = setting(None, "A LeRobot v3.0 dataset directory instead of --shards.")
    lerobot_camera: str | None = setting(None, "Camera key of the LeRobot dataset.")
    mixture: str | None = setting(None, "A weighted mixture of datasets instead of --shards: a YAML file "
                                  "(vlcmodel/data/mixture.py) or SPEC@WEIGHT,... (SPEC: shards, lerobot:DIR, "
                                  "features:DIR); batches are drawn by weight, each from one dataset.")
    features: str | None = setting(None, "A `vlcmodel embed` directory: train the temporal and text sides on its "
                                   "frame features (the image tower stays frozen), sampled like --shards.")
    clip: str = setting("tiny", "A named architecture trained from random weights (tiny, conv, vit-b32-random), "
                        "a pretrained image tower without the hub (efficientnet-lite0, an HF CLIP/SigLIP vision dir, "
                        "a timm-style ViT .safetensors/.pt), or a CLIP hub id / local dir (pretrained).")
    text_tower: str | None = setting(None, "'minilm' or a HF text-encoder dir.")
    image_size: int | None = setting(None, "Input resolution (named architectures and efficientnet-lite; a "
                                     "pretrained CLIP or ViT fixes its own).")
    fusion: str = setting("early", "early: the caption is the temporal transformer's first token (the paper); late: "
                          "the transformer sees the frames alone and the caption gates each frame state at the "
                          "score (docs/critic-learning.md, levers).")
    text_words: bool = setting(False, "Add a trainable vector per word to the caption's feature (zero at the "
                               "start): lets the verb count apart from the sentence embedding "
                               "(docs/critic-learning.md).")
    paraphrases: str | None = setting(None, "A manifest of paraphrases per Meta-World task (e.g. "
                                      "manifests/metaworld_paraphrases.json): each sample's caption is replaced by a "
                                      "random one of its task's phrasings (vlcmodel.train.paraphrase).")
    rewind: float = setting(0.0, "Video rewinding: each captioned success is also added, with this probability, "
                            "played forward to a random frame and back, as an uncaptioned failure "
                            "(vlcmodel.train.rewind).",
                            min=0.0, max=1.0)
    objective: str = setting("vlc", "vlc (contrastive + ranking) or lorel.")
    caption_negatives: int = setting(0, "Each batch caption's K nearest captions seen so far (the critic's text "
                                     "space) join the video->text softmax as negatives without videos: 'open' "
                                     "beside 'close' the drawer (vlcmodel.train.caption_negatives).", min=0)
    alpha: float = setting(33.0, "Sequential ranking weight (0: the paper's ablation).")
    alpha_warmup: int = setting(0, "Ramp the ranking weight in linearly from 0 over these first steps.", min=0)
    ranking: str = setting("absolute", "absolute: rank S(v_1:t, c) (the paper); relative: rank a success's lead "
                           "over the batch's other videos, which a score rising with the frame position alone "
                           "cannot satisfy (docs/critic-learning.md).")
    steps: int = setting(1000, "Optimizer steps of the whole run (the schedule spans them).", min=1)
    batch_size: int = setting(16, "Batch size per process.", min=1)
    lr: float = setting(1e-4, "New layers; pretrained CLIP weights get lr x --clip-lr-mult.")
    clip_lr_mult: float = setting(1e-3, "Learning-rate factor of pretrained CLIP weights.")
    freeze_text: bool = setting(False, "Freeze the pretrained text encoder (MiniLM's transformer, or the whole "
                                "CLIP text model): no gradient, and each caption is encoded once and cached. With "
                                "--features the step then runs no encoder at all.")
    weight_decay: float = setting(0.2, "AdamW weight decay.")
    warmup: int = setting(100, "Linear learning-rate warm-up steps (then cosine to 0).", min=0)
    grad_clip: float = setting(1.0, "Gradient norm clip.")
    workers: int | None = setting(None, "DataLoader workers per process (spawned; default: from the free cores, "
                                  "within what the shards allow).", min=0)
    threads: int | None = setting(None, "torch CPU threads per process (on a small CPU, 1 thread per process "
                                  "plus 1 data worker avoids oversubscription).", min=1)
    shuffle_buffer: int = setting(256, "Samples held by the seeded shuffle buffer.", min=0)
    batch_sampler: str = setting("grouped", "grouped: each batch holds G tasks x (S successes + F failures) of "
                                 "the same task (or scene group); falls back to random batches where the data "
                                 "has no failures. random: consecutive samples of the shuffled stream.")
    group_successes: int = setting(2, "S of --batch-sampler grouped.", min=1)
    group_failures: int = setting(2, "F of --batch-sampler grouped.", min=0)
    augment: bool = setting(True, "Random crop and colour augmentation (one draw per video).")
    seed: int = setting(0, "Seed of the initialisation, the data order and the augmentation.")
    max_bad: float = setting(0.05, "Fail the run when more than this fraction of the samples read were bad "
                             "(undecodable frame, broken metadata, frames of mixed sizes), judged from the 100th "
                             "sample on and at the end; bad samples are skipped and counted.", min=0.0, max=1.0)
    save_every: int = setting(500, "Checkpoint every this many steps.", min=1)
    val_every: int = setting(500, "Validate every this many steps.", min=1)
    val_limit: int | None = setting(None, "At most this many validation videos.")
    log_every: int = setting(10, "Append a metrics.jsonl row every this many steps.", min=1)
    keep: int = setting(2, "Checkpoints kept.", min=1)
    resume: bool = setting(False, "Continue from the last checkpoint in --out (the settings must match, "
                           "except --steps, --workers, --threads and what is only logged).")
    log_keys: bool = setting(False, "Write the keys each rank trained on.")
    quiet: bool = setting(False, cli=False)  # the command declares --quiet/-q itself (one flag, two names)
    stop_at: int | None = setting(None, cli=False)  # stop after this step as if interrupted (the schedule spans steps)
    precision: str = setting("auto", "fp32, bf16 (autocast; final_norm and the score head stay fp32) or auto "
                             "(bf16 on CUDA, fp32 on the CPU).")
    device: str = setting("auto", "auto (CUDA if there is one), cpu or cuda; under torchrun each process takes "
                          "its own GPU.")
    model_overrides: dict[str, Any] = setting(default_factory=dict, cli=False)  # CriticConfig fields (tests, recipes)

    def identity(self) -> dict[str, Any]:
        """The settings a resumed run must share with the one it continues (see RESUMABLE_CHANGES)."""
        d = asdict(self)
        for name in RESUMABLE_CHANGES:
            d.pop(name, None)
        return d


def _default(name: str) -> Any:
    f = {f.name: f for f in fields(TrainConfig)}.get(name)
    if f is None:
        return MISSING
    return f.default_factory() if f.default is MISSING and f.default_factory is not MISSING else f.default


def changed_settings(saved: dict[str, Any], cfg: TrainConfig) -> list[str]:
    """`--name saved -> now` for every setting that differs from the checkpoint's. A setting the saved run did
    not know yet (added later) counts as its default there, so runs made before it existed still resume."""
    now = cfg.identity()
    old = {k: v for k, v in saved.items() if k not in RESUMABLE_CHANGES}
    diffs = []
    for name in sorted(set(now) | set(old)):
        before = old[name] if name in old else _default(name)
        if before is MISSING or name not in now:
            continue  # a setting that no longer exists: nothing to compare it with
        if before != now[name]:
            diffs.append(f"--{name.replace('_', '-')} {before!r} -> {now[name]!r}")
    return diffs
