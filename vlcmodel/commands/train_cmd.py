"""`vlcmodel train`: argument parsing for vlcmodel.train (single process or under torchrun)."""

from __future__ import annotations

import typer

from vlcdata.core.errors import cli_errors


@cli_errors
def train(
    out: str = typer.Option(..., "--out", help="Run directory (checkpoints/, best/, metrics.jsonl)."),
    shards: str = typer.Option(None, "--shards", help="Training shards: glob, brace list or URLs ('::' joins)."),
    val_shards: str = typer.Option(None, "--val-shards", help="Validation shards (video->text CE, AUROC)."),
    lerobot: str = typer.Option(None, "--lerobot", help="A LeRobot v3.0 dataset directory instead of --shards."),
    lerobot_camera: str = typer.Option(None, "--lerobot-camera", help="Camera key of the LeRobot dataset."),
    clip: str = typer.Option("tiny", "--clip", help="A named architecture trained from random weights (tiny, conv, "
                             "vit-b32-random) or a CLIP hub id / local dir (pretrained)."),
    text_tower: str = typer.Option(None, "--text-tower", help="'minilm' or a HF text-encoder dir."),
    image_size: int = typer.Option(None, "--image-size", help="Input resolution (named architectures; a "
                                   "pretrained CLIP fixes its own)."),
    objective: str = typer.Option("vlc", "--objective", help="vlc (contrastive + ranking) or lorel."),
    alpha: float = typer.Option(33.0, "--alpha", help="Sequential ranking weight (0: the paper's ablation)."),
    ranking: str = typer.Option("absolute", "--ranking", help="absolute: rank S(v_1:t, c) (the paper); relative: "
                                "rank a success's lead over the batch's other videos, which a score rising with "
                                "the frame position alone cannot satisfy (docs/critic-learning.md)."),
    alpha_warmup: int = typer.Option(0, "--alpha-warmup", min=0, help="Ramp the ranking weight in over these steps."),
    steps: int = typer.Option(1000, "--steps", min=1),
    batch_size: int = typer.Option(16, "--batch-size", min=1, help="Per process."),
    lr: float = typer.Option(1e-4, "--lr", help="New layers; pretrained CLIP weights get lr x --clip-lr-mult."),
    clip_lr_mult: float = typer.Option(1e-3, "--clip-lr-mult"),
    weight_decay: float = typer.Option(0.2, "--weight-decay"),
    warmup: int = typer.Option(100, "--warmup", min=0),
    grad_clip: float = typer.Option(1.0, "--grad-clip"),
    workers: int = typer.Option(None, "--workers", min=0, help="DataLoader workers per process (spawned); default: "
                                "the free cores of each process, at most its shards."),
    threads: int = typer.Option(None, "--threads", min=1, help="torch CPU threads per process (on a small CPU, "
                                "1 thread per process plus 1 data worker avoids oversubscription)."),
    shuffle_buffer: int = typer.Option(256, "--shuffle-buffer", min=0),
    batch_sampler: str = typer.Option("grouped", "--batch-sampler", help="grouped: each batch holds G tasks x "
                                      "(S successes + F failures) of the same task (or scene group); falls back "
                                      "to random batches where the data has no failures. random: consecutive "
                                      "samples of the shuffled stream."),
    group_successes: int = typer.Option(2, "--group-successes", min=1, help="S of --batch-sampler grouped."),
    group_failures: int = typer.Option(2, "--group-failures", min=0, help="F of --batch-sampler grouped."),
    augment: bool = typer.Option(True, "--augment/--no-augment"),
    seed: int = typer.Option(0, "--seed"),
    save_every: int = typer.Option(500, "--save-every", min=1),
    val_every: int = typer.Option(500, "--val-every", min=1),
    val_limit: int = typer.Option(None, "--val-limit", help="At most this many validation videos."),
    log_every: int = typer.Option(10, "--log-every", min=1),
    keep: int = typer.Option(2, "--keep", min=1, help="Checkpoints kept."),
    resume: bool = typer.Option(False, "--resume", help="Continue from the last checkpoint in --out."),
    log_keys: bool = typer.Option(False, "--log-keys", help="Write the keys each rank trained on."),
    quiet: bool = typer.Option(False, "--quiet"),
    precision: str = typer.Option("auto", "--precision", help="fp32, bf16 or auto (bf16 on CUDA, fp32 on the CPU)."),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda (torchrun: each process its GPU)."),
) -> None:
    """Train the Video-Language Critic on streamed WebDataset shards (or a LeRobot dataset).

    Examples:

      vlcmodel train --shards 'data/mw40/train-*.tar' --val-shards 'data/mw40/val-*.tar' --out runs/mw40

      vlcmodel train --shards 'data/mw40/train-*.tar' --out runs/mw40 --resume

      vlcmodel train --lerobot data/mw-lerobot --out runs/lr --clip tiny --steps 200

      torchrun --nproc-per-node 8 -m vlcmodel train --shards 'openx/train-{000000..000999}.tar' \\
        --clip openai/clip-vit-base-patch32 --out runs/openx
    """
    from vlcmodel.train import TrainConfig
    from vlcmodel.train import train as run

    if bool(shards) == bool(lerobot):
        from vlcdata.core.errors import UserError

        raise UserError("give exactly one of --shards and --lerobot")
    cfg = TrainConfig(out=out, shards=shards, val_shards=val_shards, lerobot=lerobot, lerobot_camera=lerobot_camera,
                      clip=clip, text_tower=text_tower, image_size=image_size, objective=objective, alpha=alpha,
                      ranking=ranking, alpha_warmup=alpha_warmup,
                      steps=steps, batch_size=batch_size, lr=lr, clip_lr_mult=clip_lr_mult,
                      weight_decay=weight_decay, warmup=warmup, grad_clip=grad_clip, workers=workers,
                      threads=threads, shuffle_buffer=shuffle_buffer, batch_sampler=batch_sampler,
                      group_successes=group_successes, group_failures=group_failures, augment=augment, seed=seed,
                      save_every=save_every,
                      val_every=val_every, val_limit=val_limit, log_every=log_every, keep=keep, resume=resume,
                      log_keys=log_keys, quiet=quiet, precision=precision, device=device)
    last = run(cfg)
    if last and not quiet:
        import os

        if int(os.environ.get("RANK", "0")) == 0:
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in last.items()))
