"""The dataset card loads in Hugging Face `datasets` 4.x and 5.x, streaming and not.

`datasets` 4.x casts every streamed sample to the card's declared features and refuses a column or struct
field the card does not declare (`__key__`/`__url__`, which the WebDataset loader adds, and the source's
`extra`); 5.x drops them. The main venv holds 5.x; the LeRobot reader's venv (`VLC_LEROBOT_VENV`, built by
`.ci/run`) holds 4.1, so the same loading script runs in both.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ListedUnits, synthetic_episode

from vlcdata.dataset.card import write_card
from vlcdata.pipeline.job import DatasetJob, write_dataset
from vlcdata.pipeline.units import WorkUnit

VENV = Path(os.environ.get("VLC_LEROBOT_VENV", "/tmp/lrenv/venv"))

LOAD = r"""
import json, sys
import datasets
root, out = sys.argv[1], sys.argv[2]
result = {"version": datasets.__version__}
for streaming in (False, True):
    ds = datasets.load_dataset(root, streaming=streaming, cache_dir=out + ".cache")
    splits = {}
    for name in sorted(ds):
        rows = list(ds[name])
        first = rows[0]
        splits[name] = {
            "rows": len(rows), "columns": sorted(first),
            "json": [{k: r["json"][k] for k in ("key", "caption", "action", "state", "extra")} for r in rows]
            if "json" in first else None,
            "action": [r["action"] for r in rows] if "action" in first else None,
            "image": list(first["f007.jpg"].size) if "f007.jpg" in first else None,
        }
    result["streaming" if streaming else "loaded"] = splits
json.dump(result, open(out, "w"))
"""


class Mixed(ListedUnits):
    """Failures with a null caption, extras whose fields differ by episode, actions on some episodes only."""

    def read_unit(self, unit: WorkUnit, writer) -> None:
        for i in range(unit.payload["lo"], unit.payload["lo"] + 4):
            ep = synthetic_episode(i, split="val" if i % 5 == 0 else "train", success=i % 3 != 0)
            extra = {"seed": i, "noise": 0.5 if i % 2 else 0, "tags": ["a", "b"] if i % 2 else [],
                     "success_step": None if i % 3 == 0 else 5, "sub": {"x": i, **({"y": "s"} if i % 2 else {})}}
            if i % 2:
                ep = dataclasses.replace(ep, action=np.full((8, 3), 0.25 * i), state=np.arange(16).reshape(8, 2))
            writer.add(dataclasses.replace(ep, extra=extra))


def expected_json(i: int) -> dict:
    return {"caption": None if i % 3 == 0 else "Reach a goal",
            "action": [[0.25 * i] * 3] * 8 if i % 2 else None,
            "state": [[2.0 * t, 2.0 * t + 1] for t in range(8)] if i % 2 else None,
            "extra": {"seed": i, "noise": 0.5 if i % 2 else 0.0, "tags": ["a", "b"] if i % 2 else [],
                      "success_step": None if i % 3 == 0 else 5, "sub": {"x": i, "y": "s" if i % 2 else None}}}


@pytest.fixture(scope="module")
def wds_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("card") / "wds"
    units = [WorkUnit(u, f"u{u}", {"lo": 4 * u}) for u in range(3)]
    write_dataset(DatasetJob(out_dir=out, source=Mixed(units), units=units, fingerprint={}, command="test",
                             frame_info={"stored_frames": 8, "height": 32, "width": 32}, workers=0, quiet=True,
                             post_steps=(write_card,)))
    return out


@pytest.fixture(scope="module")
def lerobot_dir(tmp_path_factory) -> Path:
    from test_lerobot import write_toy

    out = tmp_path_factory.mktemp("card") / "lerobot"
    write_toy(out, card=True)
    return out


def _load(python: str, root: Path, tmp: Path) -> dict:
    script = tmp / "load.py"
    script.write_text(LOAD)
    out = tmp / f"{root.name}-{Path(python).parent.parent.name}.json"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": "", "HF_DATASETS_CACHE": str(tmp / "hf-cache")}
    res = subprocess.run([python, str(script), str(root), str(out)], capture_output=True, text=True, env=env,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(out.read_text())


PYTHONS = [pytest.param(sys.executable, id="datasets-5.x"),
           pytest.param(str(VENV / "bin/python"), id="datasets-4.x",
                        marks=pytest.mark.skipif(not (VENV / "bin/python").is_file(),
                                                 reason=f"no LeRobot reader venv (datasets 4.x) at {VENV}"))]


@pytest.mark.parametrize("python", PYTHONS)
def test_webdataset_card_loads_streaming_and_not(python: str, wds_dir: Path, tmp_path: Path) -> None:
    got = _load(python, wds_dir, tmp_path)
    major = int(got["version"].split(".")[0])
    assert major == (5 if python == sys.executable else 4)
    for mode in ("loaded", "streaming"):
        splits = got[mode]
        assert {s: v["rows"] for s, v in splits.items()} == {"train": 9, "val": 3}, mode
        assert splits["train"]["columns"] == ["__key__", "__url__", *[f"f{i:03d}.jpg" for i in range(8)], "json"]
        assert splits["train"]["image"] == [32, 32]
        for split in splits.values():
            for row in split["json"]:
                i = int(row["key"].rsplit("_", 1)[1])
                assert {k: row[k] for k in ("caption", "action", "state", "extra")} == expected_json(i), (mode, i)


@pytest.mark.parametrize("python", PYTHONS)
def test_lerobot_card_loads_streaming_and_not(python: str, lerobot_dir: Path, tmp_path: Path) -> None:
    from test_lerobot import NUM_FRAMES, expected_episodes

    got = _load(python, lerobot_dir, tmp_path)
    for mode in ("loaded", "streaming"):
        train = got[mode]["train"]
        assert train["rows"] == NUM_FRAMES * len(expected_episodes())
        assert {"action", "observation.state", "frame_step", "episode_index"} <= set(train["columns"])
        assert all(len(a) == 3 for a in train["action"])
