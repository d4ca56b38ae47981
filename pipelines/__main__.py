"""`python -m pipelines NAME [--set key=value ...] [--dry-run] [--force]`: run one of the paper's recipes.

Examples:

  python -m pipelines demo                          # ~10 minutes on a 2-core CPU; outputs in runs/demo
  python -m pipelines mw40 --set seeds=0,1,2         # the task-generalisation experiment (GPU)
  python -m pipelines mw50 --dry-run                 # list the steps and which are complete
  python -m pipelines openx --set openx_dir=/data/open_x --set dense_root=runs/mw50

A rerun skips steps that completed with the same command; interrupted steps resume.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipelines.recipes import DEFAULTS, RECIPES
from pipelines.runner import StepFailed, run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recipe", choices=sorted(RECIPES))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a setting")
    ap.add_argument("--dry-run", action="store_true", help="print the steps without running them")
    ap.add_argument("--force", action="store_true", help="rerun steps even if complete")
    args = ap.parse_args(argv)
    settings = dict(DEFAULTS[args.recipe])
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or key not in settings:
            print(f"error: --set {item!r}: settings of {args.recipe} are {', '.join(sorted(settings))}",
                  file=sys.stderr)
            return 2
        settings[key] = type(settings[key])(value) if not isinstance(settings[key], str) else value
    root = Path(settings["root"])
    try:
        run(args.recipe, root, RECIPES[args.recipe](settings), dry_run=args.dry_run, force=args.force)
    except StepFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if not args.dry_run:
        print(f"[{args.recipe}] complete: outputs in {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
