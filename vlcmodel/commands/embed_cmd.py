"""`vlcmodel embed`: stored frame features for frozen-feature training (`vlcmodel train --features`)."""

from __future__ import annotations

import os

import typer

from vlcdata.core.errors import cli_errors


@cli_errors
def embed(
    shards: str = typer.Option(..., "--shards", help="Source shards: glob, brace list or URLs ('::' joins)."),
    out: str = typer.Option(..., "--out", help="Features directory (features.json, encoder/, units/)."),
    critic: str = typer.Option(None, "--critic", help="Encode with this critic's image tower (a checkpoint dir)."),
    clip: str = typer.Option(None, "--clip", help="... or with a pretrained tower (efficientnet-lite0, an HF vision "
                             "dir, a timm-style state dict), a CLIP hub id / local dir, or a named architecture."),
    image_size: int = typer.Option(None, "--image-size", min=8, help="Input size of a --clip tower that takes any "
                                   "(efficientnet-lite0; default: its own) or of a named architecture."),
    rank: int = typer.Option(None, "--rank", min=0, help="This process's share (default: torchrun's RANK, else 0)."),
    world_size: int = typer.Option(None, "--world-size", min=1, help="Processes sharing the shards (default: "
                                   "torchrun's WORLD_SIZE, else 1)."),
    batch_frames: int = typer.Option(256, "--batch-frames", min=1, help="Frames encoded per forward pass."),
    device: str = typer.Option("cpu", "--device"),
    seed: int = typer.Option(0, "--seed", help="Weights of a named (random) architecture given to --clip."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar or summary."),
) -> None:
    """Encode every stored frame of every episode once; rerun the same command to resume.

    Examples:

      vlcmodel embed --shards 'data/mw40/train-*.tar' --critic runs/mw40/best --out features/mw40

      torchrun --nproc-per-node 8 -m vlcmodel embed --shards 'openx/train-{000000..000999}.tar' \\
        --clip openai/clip-vit-base-patch32 --device cuda --out features/openx

      vlcmodel embed --shards 'openx/*.tar' --clip openai/clip-vit-base-patch32 --rank 3 --world-size 16 --out f

      vlcmodel embed --shards 'data/mw40/train-*.tar' --clip efficientnet-lite0 --image-size 128 --out f/mw40
    """
    from vlcmodel.data.embed import embed as run

    rank = int(os.environ.get("RANK", 0)) if rank is None else rank
    world_size = int(os.environ.get("WORLD_SIZE", 1)) if world_size is None else world_size
    if device == "cuda" and "LOCAL_RANK" in os.environ:
        device = f"cuda:{os.environ['LOCAL_RANK']}"
    manifest = run(shards, out, critic_dir=critic, clip=clip, rank=rank, world_size=world_size,
                   batch_frames=batch_frames, device=device, seed=seed, quiet=quiet,
                   image_size=image_size)
    if not quiet:
        if manifest is None:
            print(f"rank {rank}: done; other ranks still have units to encode (the last one writes features.json)")
        else:
            print(f"{manifest['episodes']} episodes, {manifest['frames']} frames of width {manifest['dim']} in {out}")
