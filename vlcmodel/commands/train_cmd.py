"""`vlcmodel train`: the options are TrainConfig's settings (vlcmodel.train.config); runs vlcmodel.train.loop."""

from __future__ import annotations

from typing import Any

import typer

from vlcdata.core.errors import UserError, cli_errors
from vlcdata.core.settings import from_settings, settings_command
from vlcmodel.train.config import TrainConfig

QUIET = typer.Option(False, "--quiet", "-q", help="No progress bar or summary line.")


@cli_errors
@settings_command(TrainConfig)
def train(quiet: bool = QUIET, **settings: Any) -> None:
    """Train the Video-Language Critic on streamed WebDataset shards (or a LeRobot dataset).

    --resume continues from the last checkpoint in --out and refuses changed settings (it names them), except
    --steps, --workers, --threads, --device, --max-bad and what is only logged or checkpointed (--log-every,
    --log-keys, --save-every, --keep). Every setting's default is in vlcmodel/train/config.py.

    Examples:

      vlcmodel train --shards 'data/mw40/train-*.tar' --val-shards 'data/mw40/val-*.tar' --out runs/mw40

      vlcmodel train --shards 'data/mw40/train-*.tar' --val-shards 'data/mw40/val-*.tar' --out runs/mw40 --resume

      vlcmodel train --lerobot data/mw-lerobot --out runs/lr --clip tiny --steps 200

      vlcmodel embed --shards 'data/mw40/train-*.tar' --critic runs/mw40/best --out feats/mw40
      vlcmodel train --features feats/mw40 --val-shards 'data/mw40/val-*.tar' --out runs/mw40-frozen

      torchrun --nproc-per-node 8 -m vlcmodel train --shards 'openx/train-{000000..000999}.tar' \\
        --clip openai/clip-vit-base-patch32 --out runs/openx
    """
    from vlcmodel.train.loop import train as run

    if sum(bool(settings[k]) for k in ("shards", "lerobot", "features", "mixture")) != 1:
        raise UserError("give exactly one of --shards, --lerobot, --features and --mixture")
    last = run(from_settings(TrainConfig, settings, quiet=quiet))
    if last and not quiet:
        import os

        if int(os.environ.get("RANK", "0")) == 0:
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in last.items()))
