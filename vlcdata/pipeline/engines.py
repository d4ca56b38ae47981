"""Engines: where units run. Inline (this process), a local process pool, or Ray (`ray_engine`).

Every engine has one method, `run(todo, task)`, that runs `task(unit)` for each unit and yields each
unit's completion record, or a `UnitFailure` when the unit raised, in completion order. Engines know
nothing of sources, sinks or manifests: the job (`vlcdata.pipeline.job`) is one loop over what they yield.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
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


def _limit_worker(memory: int) -> None:
    """Pool worker initializer: cap the worker's address space (RLIMIT_AS), so an allocation a hostile file
    asks for fails in that worker (MemoryError, or the worker dies) instead of exhausting the machine."""
    if memory > 0:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        cap = memory if hard == resource.RLIM_INFINITY else min(memory, hard)
        resource.setrlimit(resource.RLIMIT_AS, (cap, hard))


class PoolEngine:
    """Units on a pool of `workers` spawned processes (fork is unsafe with GL contexts, TF and tokenizers).

    Untrusted data is decoded by third-party C code (numpy, TensorFlow, FFmpeg, Arrow) in these workers, under
    `worker_memory` (RLIMIT_AS). A worker that dies (a segfault, the memory cap, a kill) breaks the pool and
    every unit in flight with it; those units are retried in a fresh pool, and a unit in flight during two
    breaks is run alone in a pool of its own. A unit that kills even its lone worker is recorded as one
    rejected item with the reason (`task.crashed`), so one hostile file costs its unit, never the run, and a
    rerun does not trip over it again. A hang inside C code (a decoder that never returns, which the per-item
    timer cannot interrupt) is the same case: when no unit finishes for `unit_seconds`, the pool's workers are
    killed and its units in flight retried the same way. Nothing changes on the normal path: the same pool, the
    same tasks."""

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def run(self, todo: list[WorkUnit], task: UnitFn) -> Iterator[UnitRecord | UnitFailure]:
        strikes: dict[int, int] = {}
        queue = list(todo)
        while queue:
            alone = [u for u in queue if strikes.get(u.index, 0) >= 2]
            shared = [u for u in queue if strikes.get(u.index, 0) < 2]
            queue = []
            for unit in alone:  # one at a time: a crash now is this unit's own
                for outcome in self._pool([unit], task, 1, strikes):
                    if isinstance(outcome, WorkUnit):
                        yield self._crashed(outcome, task)
                    else:
                        yield outcome
            for outcome in self._pool(shared, task, self.workers, strikes):
                if isinstance(outcome, WorkUnit):
                    queue.append(outcome)
                else:
                    yield outcome

    @staticmethod
    def _crashed(unit: WorkUnit, task: UnitFn) -> UnitRecord | UnitFailure:
        reason = ("its worker process died while reading it (a crash, over worker_memory, or no result within "
                  "unit_seconds), twice, alone")
        record_crash = getattr(task, "crashed", None)
        if record_crash is None:
            return UnitFailure(unit.index, unit.uid, f"WorkerDied: {reason}")
        try:
            return record_crash(unit, reason)
        except Exception as exc:  # writing the record failed (a full disk): a plain unit failure
            return failure(unit, exc)

    def _pool(self, units: list[WorkUnit], task: UnitFn, workers: int,
              strikes: dict[int, int]) -> Iterator[UnitRecord | UnitFailure | WorkUnit]:
        """Run `units`; yields records and failures, and (as the WorkUnit itself) each unit lost to a broken pool."""
        if not units:
            return
        from vlcdata.core import limits

        ctx = mp.get_context("spawn")
        lim = getattr(task, "limits", None) or limits.current()
        memory, seconds = lim.worker_memory, lim.unit_seconds
        with ProcessPoolExecutor(max_workers=min(workers, len(units)), mp_context=ctx, initializer=_limit_worker,
                                 initargs=(memory,)) as pool:
            pending: dict[Future, WorkUnit] = {pool.submit(task, u): u for u in units}
            while pending:
                finished, _ = wait(pending, timeout=seconds if seconds > 0 else None, return_when=FIRST_COMPLETED)
                if not finished:  # hung: end the workers; their units then fail as a broken pool's do
                    for proc in list((getattr(pool, "_processes", None) or {}).values()):
                        proc.kill()
                    continue
                for fut in finished:
                    unit = pending.pop(fut)
                    try:
                        record = fut.result()
                    except BrokenProcessPool:  # a worker died: every unit in flight is lost, none is to blame yet
                        strikes[unit.index] = strikes.get(unit.index, 0) + 1
                        yield unit
                        continue
                    except Exception as exc:  # the unit raised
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
