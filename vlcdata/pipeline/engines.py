"""Engines: where units run. Inline (this process), a local process pool, or Ray (`ray_engine`).

Every engine has one method, `run(todo, task)`, that runs `task(unit)` for each unit and yields each
unit's completion record, or a `UnitFailure` when the unit raised, in completion order. Engines know
nothing of sources, sinks or manifests: the job (`vlcdata.pipeline.job`) is one loop over what they yield.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Protocol

from vlcdata.core.errors import UserError
from vlcdata.pipeline.units import UnitFailure, UnitFn, UnitRecord, WorkUnit, failure

ENGINES = ("local", "ray")  # what --engine accepts; local with --workers 0 runs inline


class Engine(Protocol):
    def run(self, todo: list[WorkUnit], task: UnitFn) -> Iterator[UnitRecord | UnitFailure]: ...


class InlineEngine:
    """Units one after another in this process (debugging, tests, tiny jobs)."""

    def run(self, todo: list[WorkUnit], task: UnitFn) -> Iterator[UnitRecord | UnitFailure]:
        for unit in todo:
            try:
                record = task(unit)
            except Exception as exc:  # a unit crashed: keep the others, report, resumable
                yield failure(unit, exc)
                continue
            yield record


class PoolEngine:
    """Units on a pool of `workers` spawned processes (fork is unsafe with GL contexts, TF and tokenizers)."""

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def run(self, todo: list[WorkUnit], task: UnitFn) -> Iterator[UnitRecord | UnitFailure]:
        if not todo:
            return
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(self.workers, len(todo)), mp_context=ctx) as pool:
            pending: dict[Future, WorkUnit] = {pool.submit(task, u): u for u in todo}
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    unit = pending.pop(fut)
                    try:
                        record = fut.result()
                    except Exception as exc:  # the unit raised, or its worker died
                        yield failure(unit, exc)
                        continue
                    yield record


def make_engine(engine: str = "local", workers: int = 1, ray_address: str | None = None) -> Engine:
    """The engine for `--engine` / `--workers` / `--ray-address`."""
    if engine == "ray":
        from vlcdata.pipeline.ray_engine import RayEngine

        return RayEngine(ray_address)
    if engine != "local":
        raise UserError(f"unknown --engine {engine!r}; choose local or ray")
    return InlineEngine() if workers <= 0 else PoolEngine(workers)
