"""Data with one caption and no failures: `vlcdata stats`, the ingest summary and `vlcmodel train` say, in
plain words, that the critic cannot learn from it and what would help (issue 25, item 7)."""

from __future__ import annotations

from pathlib import Path

from conftest import ListedUnits, synthetic_episode, write_toy_train_val
from typer.testing import CliRunner

from vlcdata.cli import app as data_app
from vlcdata.pipeline.job import DatasetJob, write_dataset
from vlcdata.pipeline.units import WorkUnit
from vlcmodel.data.streams import StreamSettings, training_stream
from vlcmodel.train.data_check import ContrastCheck
from vlcmodel.train.loop import TrainConfig, train

WARNING = ("warning: one {} and no failures: the contrastive loss has nothing to contrast, so loss, CE and rank "
           "fall to 0 within a few steps and the critic learns nothing. What would help: episodes of more tasks or "
           "captions, failed episodes (kept as negatives), or mixing in another dataset")


class OneTask(ListedUnits):
    def read_unit(self, unit, writer) -> None:
        for i in unit.payload["ids"]:
            writer.add(synthetic_episode(i, task="red-box", caption="pick up the red box"))


def _one_caption(out: Path) -> Path:
    units = [WorkUnit(0, "u0", {"ids": list(range(16))})]
    write_dataset(DatasetJob(out_dir=out, source=OneTask(units), units=units, fingerprint={"one": 1},
                             command="test", frame_info={"stored_frames": 8, "height": 32, "width": 32}, quiet=True))
    return out


def _cfg(shards: str, out: Path) -> TrainConfig:
    return TrainConfig(out=str(out), shards=shards, clip="tiny", image_size=32, batch_size=8, steps=3, warmup=1,
                       lr=1e-3, workers=0, shuffle_buffer=8, save_every=3, val_every=1000, log_every=1, quiet=True,
                       seed=0)


def test_stats_and_train_say_one_caption_without_failures_learns_nothing(tmp_path: Path, capsys) -> None:
    data = _one_caption(tmp_path / "one")
    res = CliRunner().invoke(data_app, ["stats", str(data)])
    assert res.exit_code == 0 and WARNING.format("task ('red-box')") in res.output.splitlines(), res.output
    train(_cfg(f"{data}/*.tar", tmp_path / "run"))
    err = capsys.readouterr().err
    assert WARNING.format("caption ('pick up the red box')") + " (seen in the first 3 batches)" in err, err


def test_data_with_captions_and_failures_gets_no_such_warning(tmp_path: Path) -> None:
    toy = write_toy_train_val(tmp_path / "toy", train=(16, 1), val=(4, 1))
    res = CliRunner().invoke(data_app, ["stats", str(toy / "train")])
    assert res.exit_code == 0 and "nothing to contrast" not in res.output, res.output
    check = ContrastCheck(window=2)  # the trainer's check over the toy's real batches (captions and failures)
    stream = training_stream("shards", [str(p) for p in sorted((toy / "train").glob("*.tar"))],
                         StreamSettings(image_size=32, train=False, seed=0), 8, repeat=False)
    assert [check.update(b) for b in stream] == [None, None] and check.done
