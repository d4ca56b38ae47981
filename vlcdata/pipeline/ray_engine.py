"""Units on Ray: one Ray task per unit, running the same `UnitTask` as the local engines.

Each task writes its unit's shards and completion record straight into OUT, so OUT must be a path
every Ray node sees (a shared filesystem); the driver only collects the records. A unit that raises is
reported as a `UnitFailure` and the others go on, exactly as on the local pool, so a rerun resumes.
"""

from __future__ import annotations

from collections.abc import Iterator

from vlcdata.core.errors import UserError
from vlcdata.pipeline.units import UnitFailure, UnitFn, UnitRecord, WorkUnit, failure


def _call(task: UnitFn, unit: WorkUnit) -> UnitRecord:
    return task(unit)


class RayEngine:
    def __init__(self, address: str | None = None) -> None:
        self.address = address

    def run(self, todo: list[WorkUnit], task: UnitFn) -> Iterator[UnitRecord | UnitFailure]:
        """Yield each unit's completion record (or its failure) as its Ray task finishes."""
        if not todo:
            return
        try:
            import ray
        except ImportError:
            raise UserError("--engine ray needs Ray: pip install '.[ray]'") from None
        started_here = False
        if not ray.is_initialized():
            try:
                ray.init(address=self.address, log_to_driver=False, include_dashboard=False)
            except ConnectionError as exc:
                raise UserError(f"cannot reach the Ray cluster at {self.address!r}: {exc}") from None
            started_here = True
        try:
            remote = ray.remote(num_cpus=1, max_retries=0)(_call)
            task_ref = ray.put(task)
            pending = {remote.remote(task_ref, u): u for u in todo}
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    unit = pending.pop(ref)
                    try:
                        record = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:
                        yield failure(unit, exc.cause if getattr(exc, "cause", None) is not None else exc)
                        continue
                    except ray.exceptions.RayError as exc:  # worker died, object lost, ...
                        yield failure(unit, exc)
                        continue
                    yield record
        finally:
            if started_here:
                ray.shutdown()
