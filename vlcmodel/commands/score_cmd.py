"""`vlcmodel score`: per-time-step scores of stored episodes or of a video file."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from vlcdata.core.errors import UserError, cli_errors


@cli_errors
def score(
    critic: str = typer.Option(..., "--critic", help="A critic checkpoint directory (e.g. runs/mw40/best)."),
    shards: str = typer.Option(None, "--shards", help="Score episodes of these shards (glob or brace list)."),
    video: str = typer.Option(None, "--video", help="Score a video file instead (mp4, webm, ...)."),
    caption: str = typer.Option(None, "--caption", help="Caption to score against (required with --video)."),
    limit: int = typer.Option(4, "--limit", min=1, help="Episodes scored from --shards."),
    plot: str = typer.Option(None, "--plot", help="Write a PNG plot of the scores here."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON line per episode."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA if there is one), cpu or cuda[:N]."),
    precision: str = typer.Option("auto", "--precision", help="fp32, bf16 or auto (bf16 on CUDA, fp32 on the CPU)."),
) -> None:
    """Print the critic's score S(v_1:t, c) at every sampled time step.

    Examples:

      vlcmodel score --critic runs/mw40/best --shards 'data/mw40/val-*.tar' --limit 4 --plot scores.png

      vlcmodel score --critic runs/mw40/best --video episode.mp4 --caption "Open a drawer"
    """
    from vlcmodel.model.checkpoint import load_critic
    from vlcmodel.model.device import resolve_device, resolve_precision
    from vlcmodel.reward.score import iter_shard_episodes, plot_scores, score_stored, score_video

    if bool(shards) == bool(video):
        raise UserError("give exactly one of --shards and --video")
    if video and not caption:
        raise UserError("--video needs --caption")
    if plot:
        from vlcdata.core.owned import check_file_target

        check_file_target(Path(plot), "--plot")  # never replace a file of the user's, before any work
    dev = resolve_device(device)
    model = load_critic(critic, device=dev).set_precision(resolve_precision(precision, dev))
    results = [score_video(model, video, caption)] if video else score_stored(
        model, iter_shard_episodes(shards), limit, caption)
    for r in results:
        if as_json:
            print(json.dumps(r))
            continue
        tag = "" if r["success"] is None else ("success" if r["success"] else "failure")
        print(f"{r['key']}  {tag}  caption={r['caption']!r}")
        print("  step  " + " ".join(f"{s:>7d}" for s in r["steps"]))
        print("  score " + " ".join(f"{v:>7.3f}" for v in r["scores"]))
    if plot:
        plot_scores(results, plot)
        print(f"plot: {plot}")
