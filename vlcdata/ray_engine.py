"""Run work units on Ray: the same `run_unit` as the local pool, one Ray task per unit.

Each task writes its unit's shards and completion record straight into OUT, so OUT must be a path
every Ray node sees (a shared filesystem); the driver only collects the records. A unit that raises is
reported as an error string and the others go on, exactly as on the local pool, so a rerun resumes.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from vlcdata.errors import UserError
from vlcdata.executor import UnitFn, WorkUnit, run_unit
from vlcdata.sinks import Sink


def run_on_ray(
    todo: list[WorkUnit], unit_fn: UnitFn, sink: Sink, out_dir: Path, address: str | None = None
) -> Iterator[dict[str, Any] | str]:
    """Yield each unit's completion record (or "uid: error") as its Ray task finishes."""
    if not todo:
        return
    try:
        import ray
    except ImportError:
        raise UserError("--engine ray needs Ray: pip install '.[ray]'") from None
    started_here = False
    if not ray.is_initialized():
        try:
            ray.init(address=address, log_to_driver=False, include_dashboard=False)
        except ConnectionError as exc:
            raise UserError(f"cannot reach the Ray cluster at {address!r}: {exc}") from None
        started_here = True
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_unit)
        pending = {task.remote(u, unit_fn, sink, Path(out_dir)): u for u in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                unit = pending.pop(ref)
                try:
                    yield ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    cause = exc.cause if getattr(exc, "cause", None) is not None else exc
                    yield f"{unit.uid}: {type(cause).__name__}: {cause}"
                except ray.exceptions.RayError as exc:  # worker died, object lost, ...
                    yield f"{unit.uid}: {type(exc).__name__}: {exc}"
    finally:
        if started_here:
            ray.shutdown()
