"""Do two checkouts' data commands write the same bytes? Every generate/ingest command, on the test fixtures.

    python benchmarks/same_outputs.py --old /path/to/main --new . --work /tmp/same

Builds the test fixtures once (a VLMbench layout, the Open X RLDS builders, a GR00T-like LeRobot v2.0
dataset; the LeRobot v3.0 input is the Meta-World command's own lerobot output), then runs each command
line below with PYTHONPATH=OLD and again with PYTHONPATH=NEW, each time into the same --out path (moved
aside in between, so the recorded command and paths are the same), and compares every file of the two
outputs byte for byte (the dataset, manifest.json, the card, .vlcdata/run.json and every completion
record), and the command's stdout. No file of a vlcdata output records a time; the one file left out is
`.vlcdata/lock`, which holds the writing process's id.
Then the new code reruns each command into a copy of the old output: the fingerprint must match (a
dataset written before resumes, nothing is refused or redone) and the files must stay the same.
Exit 0 when everything is identical; otherwise each difference is listed and the exit status is 1.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1] / "tests"
SMALL = ["--frames", "4", "--resolution", "32", "--workers", "0", "--quiet"]


def build_fixtures(work: Path) -> dict[str, Path]:
    """The test suite's own fixture builders (tests/), into WORK/inputs."""
    sys.path.insert(0, str(TESTS))
    import openx_fixtures
    import test_lerobot_wild
    import vlmbench_fixture

    inputs = work / "inputs"
    paths = {"vlmbench": inputs / "vlmbench", "openx": inputs / "openx", "groot": inputs / "groot",
             "mw_lerobot": work / "out" / "mw-lerobot"}
    if (inputs / "complete").is_file():  # built by an earlier call with the same --work
        return paths
    shutil.rmtree(inputs, ignore_errors=True)
    vlmbench_fixture.build_layout(paths["vlmbench"], vlmbench_fixture.default_layout())
    openx_fixtures.build_all(paths["openx"])
    test_lerobot_wild.build_groot_like(paths["groot"])
    (inputs / "complete").write_text("")
    return paths


def commands(inp: dict[str, Path]) -> list[tuple[str, list[str]]]:
    """(name, argv after `vlcdata`); the order matters: mw-lerobot is the input of lerobot-ours-*."""
    mw = ["generate", "metaworld", "--tasks", "reach-v3", "--successes", "2", "--failures", "2", *SMALL]
    lr = ["ingest", "lerobot", *SMALL]
    vb = ["ingest", "vlmbench", "--root", str(inp["vlmbench"]), *SMALL]
    ox = ["ingest", "openx", "--data-dir", str(inp["openx"]), *SMALL]
    return [
        ("mw-wds", mw),
        ("mw-lerobot", [*mw, "--format", "lerobot"]),
        ("mw-test-split", [*mw, "--split-name", "test", "--noise", "0.5", "--seed", "3", "--episodes-per-unit", "1"]),
        ("mw-shortfall", [*mw, "--noise", "0", "--max-draws", "2"]),  # unfillable failure slots: warned, not failed
        ("lerobot-ours-wds", [*lr, "--root", str(inp["mw_lerobot"])]),
        ("lerobot-ours-lerobot", [*lr, "--root", str(inp["mw_lerobot"]), "--format", "lerobot"]),
        ("lerobot-groot-wds", [*lr, "--root", str(inp["groot"]), "--val-fraction", "0.5", "--limit", "2"]),
        ("lerobot-groot-lerobot", [*lr, "--root", str(inp["groot"]), "--format", "lerobot", "--aspect", "pad"]),
        ("vlmbench-wds", vb),
        ("vlmbench-lerobot", [*vb, "--format", "lerobot"]),
        ("vlmbench-splits", [*vb, "--splits", "test,train", "--camera", "wrist"]),
        ("openx-wds", ox),
        ("openx-lerobot", [*ox, "--format", "lerobot", "--val-fraction", "0.3"]),
        ("openx-bridge", [*ox, "--datasets", "bridge", "--aspect", "pad"]),
    ]


def run(tree: Path, argv: list[str], out: Path) -> tuple[int, str]:
    env = {**os.environ, "PYTHONPATH": str(tree), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "HF_HUB_OFFLINE": "1"}
    res = subprocess.run([sys.executable, "-m", "vlcdata.cli", *argv, "--out", str(out)], env=env,
                         capture_output=True, text=True, cwd=tree)  # cwd: `-m` puts it first on sys.path
    if res.returncode != 0:
        print(f"  {tree}: exit {res.returncode}: {res.stderr.strip().splitlines()[-1:]}", flush=True)
    return res.returncode, res.stdout + res.stderr


RUN_SPECIFIC = {".vlcdata/lock"}  # the pid of the process that wrote the dataset


def files_of(tree: Path) -> set[str]:
    return {p.relative_to(tree).as_posix() for p in tree.rglob("*") if p.is_file()} - RUN_SPECIFIC


def compare(a: Path, b: Path) -> list[str]:
    """Every difference between two output trees: files only in one, files whose bytes differ."""
    fa, fb = files_of(a), files_of(b)
    diffs = [f"only in old: {f}" for f in sorted(fa - fb)] + [f"only in new: {f}" for f in sorted(fb - fa)]
    diffs += [f"differs: {f}" for f in sorted(fa & fb) if not filecmp.cmp(a / f, b / f, shallow=False)]
    return diffs


def check(name: str, argv: list[str], work: Path, old: Path, new: Path) -> list[str]:
    """Run one command with each tree into the same --out, then resume the old output with the new tree."""
    out, results = work / "out" / name, {}
    for tag, tree in (("old", old), ("new", new)):
        shutil.rmtree(out, ignore_errors=True)
        results[tag] = run(tree, argv, out)
        shutil.rmtree(work / tag / name, ignore_errors=True)
        (work / tag).mkdir(parents=True, exist_ok=True)
        if out.exists():
            shutil.copytree(out, work / tag / name)
    diffs = compare(work / "old" / name, work / "new" / name)
    if results["old"][0] != 0:  # every command line here is a valid run
        diffs.append(f"the old tree failed: {results['old'][1][-2000:]}")
    if results["old"] != results["new"]:
        diffs.append(f"exit status or output differs: {results['old']!r:.2000} vs {results['new']!r:.2000}")
    shutil.rmtree(out, ignore_errors=True)  # resume: the new tree on the old tree's output
    shutil.copytree(work / "old" / name, out)
    resumed = run(new, argv, out)
    diffs += [f"resumed: {d}" for d in compare(work / "old" / name, out)]
    if resumed[0] != results["old"][0]:
        diffs.append(f"resumed: exit {resumed[0]}: {resumed[1][-2000:]}")
    shutil.rmtree(out)  # mw-lerobot is the input of lerobot-ours-*: the old tree's output
    shutil.copytree(work / "old" / name, out)
    return diffs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, required=True)
    ap.add_argument("--new", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True)
    args = ap.parse_args()
    work, old, new = args.work.resolve(), args.old.resolve(), args.new.resolve()
    for tree in (old, new):  # each run must import its own tree's vlcdata
        where = subprocess.run([sys.executable, "-c", "import vlcdata; print(vlcdata.__file__)"], cwd=tree,
                               env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True, text=True)
        assert Path(where.stdout.strip()).is_relative_to(tree), (tree, where.stdout, where.stderr)
    failed = 0
    for name, argv in commands(build_fixtures(work)):
        diffs = check(name, argv, work, old, new)
        files = len(files_of(work / "new" / name))
        print(f"{name}: {files} files, {'identical' if not diffs else 'DIFFERENT'}", flush=True)
        for d in diffs:
            print(f"  {d}")
        failed += bool(diffs)
    print("all identical" if not failed else f"{failed} command(s) differ or failed")
    return int(bool(failed))


if __name__ == "__main__":
    sys.exit(main())
