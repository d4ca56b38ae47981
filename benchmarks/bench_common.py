"""Shared benchmark options (benchmarks are run as scripts: `python benchmarks/NAME.py`)."""

from __future__ import annotations

import argparse

import torch


def add_threads_option(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads for both sides (default 1: on a shared 2-core machine, multi-threaded "
                         "timings of these small GEMMs swing by 10x with OpenMP contention; 0 = torch's default)")


def apply_threads(args: argparse.Namespace) -> None:
    if args.threads:
        torch.set_num_threads(args.threads)
