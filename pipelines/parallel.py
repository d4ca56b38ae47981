"""`python -m pipelines.parallel --jobs N --commands JSON`: run independent resumable commands, N at a time.

Why: the runner runs one step after another, and one SAC run keeps one core busy; a recipe step made of
this command keeps N cores busy with the runs of several seeds/rewards. Each command resumes its own work
(SAC checkpoints), so a killed fan-out continues where each run stopped. Children get SIGKILL when this
process dies (Linux `PR_SET_PDEATHSIG`), as this process gets it from the recipe's runner, so a kill -9 of the
recipe never leaves a run writing behind a resumed copy of itself.
Exit status: 0 when every command exited 0, else 1 (after the others finished).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from pipelines.runner import die_with_parent


def run_all(commands: list[list[str]], jobs: int) -> int:
    """Run the argvs, at most `jobs` at once, in order of the list; the number that failed."""
    pending, running, failed = list(commands), [], 0
    while pending or running:
        while pending and len(running) < jobs:
            argv = pending.pop(0)
            running.append((argv, subprocess.Popen(argv, preexec_fn=die_with_parent)))
        time.sleep(0.2)
        for item in list(running):
            rc = item[1].poll()
            if rc is not None:
                running.remove(item)
                if rc != 0:
                    failed += 1
                    print(f"error: exit {rc}: {' '.join(item[0])}", file=sys.stderr, flush=True)
    return failed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines.parallel", description=__doc__)
    ap.add_argument("--jobs", type=int, default=2, help="commands running at once")
    ap.add_argument("--commands", required=True, help="JSON list of argv lists")
    args = ap.parse_args(argv)
    commands = json.loads(args.commands)
    if not isinstance(commands, list) or not all(isinstance(c, list) and c for c in commands):
        print("error: --commands must be a JSON list of non-empty argv lists", file=sys.stderr)
        return 2
    return 1 if run_all(commands, max(1, args.jobs)) else 0


if __name__ == "__main__":
    sys.exit(main())
