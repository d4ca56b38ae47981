"""`vlcmodel`: train the critic, score videos with it, evaluate it as a reward."""

from __future__ import annotations

import typer

from vlcmodel.commands import embed_cmd, score_cmd, train_cmd
from vlcmodel.eval.cli import eval_app

app = typer.Typer(
    name="vlcmodel",
    help="Train and use the Video-Language Critic.\n\n"
    "Examples:\n\n"
    "  vlcmodel train --shards 'data/mw40/train-*.tar' --val-shards 'data/mw40/val-*.tar' --out runs/mw40\n\n"
    "  torchrun --nproc-per-node 8 -m vlcmodel train --shards 'openx/train-{000000..000999}.tar' --out runs/openx\n\n"
    "  vlcmodel embed --shards 'data/mw40/train-*.tar' --critic runs/mw40/best --out features/mw40\n\n"
    "  vlcmodel score --critic runs/mw40/best --shards 'data/mw40/val-*.tar' --limit 4 --plot scores.png",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("train")(train_cmd.train)
app.command("score")(score_cmd.score)
app.command("embed")(embed_cmd.embed)
app.add_typer(eval_app, name="eval")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
