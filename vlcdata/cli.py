"""`vlcdata`: build video-caption datasets (WebDataset or LeRobot v3.0) from robot videos."""

from __future__ import annotations

import typer

from vlcdata.commands import combine, dataset_tools, lerobot, metaworld, openx, view, vlmbench

app = typer.Typer(
    name="vlcdata",
    help="Build video-caption datasets for the Video-Language Critic.\n\n"
    "Examples:\n\n"
    "  vlcdata generate metaworld --tasks reach-v3 --successes 4 --failures 4 --out data/mw-small\n\n"
    "  vlcdata validate data/mw-small\n\n"
    "  vlcdata card data/mw-small",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
generate_app = typer.Typer(help="Generate datasets in simulation.", no_args_is_help=True)
ingest_app = typer.Typer(help="Convert existing robot datasets.", no_args_is_help=True)
app.add_typer(generate_app, name="generate")
app.add_typer(ingest_app, name="ingest")

dataset_tools.register(app)
app.command("view")(view.view)
combine.register(app)
# Command modules import their heavy dependencies (MuJoCo, TensorFlow, PyAV) inside the command, so --help is fast.
generate_app.command("metaworld")(metaworld.generate)
ingest_app.command("openx")(openx.ingest_openx)
ingest_app.command("vlmbench")(vlmbench.ingest_vlmbench)
ingest_app.command("lerobot")(lerobot.ingest_lerobot)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
