"""`vlcdata view`: a static HTML report of a dataset, and with --critic of what a critic makes of it."""

from __future__ import annotations

from pathlib import Path

import typer

from vlcdata.core.errors import UserError, cli_errors


@cli_errors
def view(
    directory: Path = typer.Argument(..., help="Dataset directory: a vlc dataset (either storage) or a LeRobot one."),
    out: Path = typer.Option(..., "--out", help="Report directory to write (index.html inside); replaced whole."),
    critic: Path = typer.Option(None, "--critic", help="A critic checkpoint (RUN/best): score every episode shown."),
    limit: int = typer.Option(200, "--limit", min=1, help="Most episodes shown, sampled evenly per task and outcome."),
    camera: str = typer.Option(None, "--camera", help="LeRobot: the camera to show (default: the first with files)."),
    device: str = typer.Option("cpu", "--device", help="Device the critic runs on (cpu, cuda)."),
) -> None:
    """Write a self-contained HTML report of a dataset: a summary, and a grid of episodes (the critic's 12
    evaluation frames, caption, label, source) filterable by task, split and outcome. With --critic, each
    episode's score curve, a per-caption ranking of successes and failures, and the worst mistakes. Opens
    from disk: no server, no network.

    Examples:

      vlcdata view data/mw50 --out reports/mw50

      vlcdata view data/mw50 --critic runs/mw50/best --out reports/mw50-critic --limit 100
    """
    from vlcdata.view.report import check_out, write_report
    from vlcdata.view.source import read_dataset

    check_out(out, directory)  # before reading a large dataset
    if critic is not None and not critic.is_dir():
        raise UserError(f"--critic {critic}: no such checkpoint directory")
    dataset = read_dataset(directory, limit, camera)
    if not dataset.episodes:
        raise UserError(f"{directory}: no episode to show")
    scores = None
    if critic is not None:
        from vlcdata.view.critic import score_view

        scores = score_view(dataset, critic, device)
    index = write_report(dataset, out, scores)
    typer.echo(f"wrote {index} ({len(dataset.episodes)} of {dataset.seen} episodes"
               + (f", {len(scores)} scored" if scores is not None else "") + ")")
