"""Weighted mixtures of training datasets (`--mixture mix.yaml`, or `SPEC@WEIGHT,...` on the command line).

Each entry is one dataset (WebDataset shards, a LeRobot directory or a feature set) with a sampling weight,
optionally a task filter and a caption rewrite. Every batch comes from one entry, composed by that entry's
own batcher (grouped by task as for one dataset), so a group never mixes datasets. Which entry a batch comes
from is a smooth weighted round-robin over the batch index: deterministic, and at every prefix of the stream
each entry's share of batches is within one batch of its weight (independent draws would be off by about
1.3% after 10k samples at weight 0.7), so a short or resumed run sees the weights too. Weights, not dataset
sizes, decide: an entry that runs out starts its next epoch, as a single dataset's stream does.

Resume is exact for the same reason one dataset's is: the entry sequence and every entry's batches are pure
functions of the seed, rank and worker, so skipping the first N batches re-composes them without decoding.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from vlcdata.core.errors import DataError, UserError
from vlcmodel.data.batching import BatchSettings, Item, make_batches
from vlcmodel.data.streams import (
    KINDS,
    BatchStream,
    SampleMaker,
    StreamSettings,
    TrainingStream,
    collate,
    node_rank,
    training_stream,
    worker_info,
)


@dataclass(frozen=True)
class MixtureEntry:
    """One dataset of a mixture."""

    name: str
    kind: str  # shards, lerobot or features
    path: str  # a shard spec (glob, brace list, `::`), or a directory
    weight: float
    tasks: tuple[str, ...] = ()  # keep only these tasks (empty: all)
    datasets: tuple[str, ...] = ()  # keep only episodes of these source datasets (empty: all), e.g. one Open X set
    captions: dict[str, str] = field(default_factory=dict)  # rewrite: original caption -> caption trained on
    camera: str | None = None  # LeRobot camera

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, self.kind: self.path, "weight": self.weight, "tasks": list(self.tasks),
                **({"datasets": list(self.datasets)} if self.datasets else {}),
                "captions": dict(self.captions), **({"camera": self.camera} if self.camera else {})}


def _entry(raw: Any, i: int, where: str) -> MixtureEntry:
    if not isinstance(raw, dict):
        raise UserError(f"{where}: entry {i} is not a mapping")
    kinds = [k for k in KINDS if k in raw]
    if len(kinds) != 1:
        raise UserError(f"{where}: entry {i} needs exactly one of {', '.join(KINDS)}")
    unknown = sorted(set(raw) - {*KINDS, "name", "weight", "tasks", "datasets", "captions", "camera"})
    if unknown:
        raise UserError(f"{where}: entry {i}: unknown key {unknown[0]!r}")
    weight = raw.get("weight", 1.0)
    if isinstance(weight, bool) or not isinstance(weight, int | float) or not weight > 0:
        raise UserError(f"{where}: entry {i}: weight must be a number above 0, got {weight!r}")
    tasks, captions = raw.get("tasks") or [], raw.get("captions") or {}
    if not isinstance(tasks, list) or not all(isinstance(t, str) for t in tasks):
        raise UserError(f"{where}: entry {i}: tasks must be a list of task names")
    datasets = raw.get("datasets") or []
    if not isinstance(datasets, list) or not all(isinstance(d, str) for d in datasets):
        raise UserError(f"{where}: entry {i}: datasets must be a list of source dataset names")
    if not isinstance(captions, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                 for k, v in captions.items()):
        raise UserError(f"{where}: entry {i}: captions must map original captions to new ones")
    path = str(raw[kinds[0]])
    first = Path(path.split("::")[0])  # a shard pattern is named after its directory
    named = first.parent if any(c in first.name for c in "*?[{") or first.name.endswith(".tar") else first
    name = str(raw.get("name") or named.name or f"dataset{i}")
    return MixtureEntry(name, kinds[0], path, float(weight), tuple(tasks), tuple(datasets), dict(captions),
                        raw.get("camera"))


def parse_mixture(spec: str) -> list[MixtureEntry]:
    """A mixture from a YAML file (`datasets: [{shards|lerobot|features: ..., weight: ..., ...}]`) or the short
    form `SPEC@WEIGHT,SPEC@WEIGHT` (SPEC: a shard glob, `lerobot:DIR` or `features:DIR`)."""
    if spec.endswith((".yaml", ".yml")):
        path = Path(spec)
        if not path.is_file():
            raise UserError(f"--mixture {spec}: no such file")
        try:
            doc = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise UserError(f"--mixture {spec}: not YAML ({str(exc).splitlines()[0]})") from None
        raw = doc.get("datasets") if isinstance(doc, dict) else None
        if not isinstance(raw, list) or not raw:
            raise UserError(f"--mixture {spec}: needs a non-empty `datasets:` list")
    else:
        raw = []
        for part in spec.split(","):
            target, sep, weight = part.rpartition("@")
            if not sep or not target:
                raise UserError(f"--mixture: {part!r} is not SPEC@WEIGHT")
            try:
                w = float(weight)
            except ValueError:
                raise UserError(f"--mixture: {part!r}: weight {weight!r} is not a number") from None
            kind, _, rest = target.partition(":")
            raw.append({kind: rest, "weight": w} if kind in ("lerobot", "features") and rest else
                       {"shards": target, "weight": w})
    entries = [_entry(r, i, f"--mixture {spec}") for i, r in enumerate(raw)]
    names = [e.name for e in entries]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup:
        raise UserError(f"--mixture: two entries are named {dup!r}; give each a `name`")
    if len({e.kind == "features" for e in entries}) > 1:
        raise UserError("--mixture: feature sets and frame datasets cannot share batches' shape; use one kind")
    return entries


def smooth_round_robin(weights: list[float]) -> Iterator[int]:
    """Entry indices, forever: each step every entry gains its weight, the richest is picked and pays the
    total (nginx's smooth weighted round-robin). After n picks entry i has n * w_i / sum(w) of them, +-1."""
    total = sum(weights)
    credit = [0.0] * len(weights)
    while True:
        for i, w in enumerate(weights):
            credit[i] += w
        best = max(range(len(weights)), key=lambda i: (credit[i], -i))
        credit[best] -= total
        yield best


def _component(entry: MixtureEntry, settings: StreamSettings, batch_size: int, shuffle_buffer: int) -> TrainingStream:
    return training_stream(entry.kind, entry.path, settings, batch_size, shuffle_buffer=shuffle_buffer,
                           camera=entry.camera, option=f"--mixture {entry.name}: {entry.path}")


class MixtureStream(BatchStream):
    """Batches from several datasets by weight; each batch dict also says which entry it came from
    (`"dataset"`), so the trainer counts the samples taken from each."""

    def __init__(self, entries: list[MixtureEntry], settings: StreamSettings, batch_size: int, *,
                 shuffle_buffer: int = 256, start_batches: int = 0, batching: BatchSettings | None = None) -> None:
        super().__init__(settings, batch_size, True, start_batches, batching)
        self.entries = list(entries)
        self.components = [_component(e, settings, batch_size, shuffle_buffer) for e in self.entries]

    def _items(self, i: int) -> Iterator[Item]:
        """Entry i's items with its task filter and caption rewrite applied."""
        entry, comp = self.entries[i], self.components[i]
        for meta, num_stored, fetch, epoch in comp._epochs():
            if entry.tasks and str(meta.get("task")) not in entry.tasks:
                continue
            if entry.datasets and str(meta.get("dataset")) not in entry.datasets:
                continue
            if entry.captions and meta.get("caption") in entry.captions:
                meta = {**meta, "caption": entry.captions[meta["caption"]]}
            yield meta, num_stored, fetch, epoch

    def planned(self, worker: int = 0, num_workers: int = 1) -> Iterator[tuple[int, list[Item]]]:
        """(entry index, still-encoded items) of every batch of this rank's logical `worker`, in order."""
        rank, _ = node_rank()
        batchers = []
        for i, comp in enumerate(self.components):
            comp.worker_split = (worker, num_workers)
            batchers.append(make_batches(self._items(i), self.batch_size, self.batching,
                                         [self.settings.seed, rank, worker, i]))
        for i in smooth_round_robin([e.weight for e in self.entries]):
            items = next(batchers[i], None)
            if items is None:
                raise UserError(f"--mixture {self.entries[i].name}: no training data for this process's worker "
                                f"{worker} (too few shards or episodes, or none of its tasks or datasets)")
            yield i, items

    def __iter__(self) -> Iterator[dict[str, Any]]:
        maker = SampleMaker(self.settings)
        worker, num_workers = worker_info()
        worker = (worker + self.start_batches) % num_workers  # as `BatchStream.__iter__`
        self.worker_split = (worker, num_workers)
        skip = max(0, (self.start_batches - worker + num_workers - 1) // num_workers)
        for i, items in self.planned(worker, num_workers):
            if skip > 0:  # resume: the batch was composed as before, but nothing in it is decoded
                skip -= 1
                for comp in self.components:
                    comp.rejected = []
                continue
            samples, bad = [], []
            for meta, num_stored, fetch, epoch in items:
                try:
                    samples.append(maker.make(meta, num_stored, fetch, epoch))
                except DataError as exc:
                    bad.append(str(exc))
            for comp in self.components:
                bad, comp.rejected = bad + comp.rejected, []
            if not samples:
                raise DataError(f"every sample of a batch was bad; the first: {bad[0]}")
            yield {**collate(samples), "bad": bad, "read": len(samples) + len(bad), "dataset": self.entries[i].name}


class MixtureCounts:
    """Samples taken from each entry, for trainer_state.json and the checkpoint's config."""

    def __init__(self, entries: list[MixtureEntry], saved: dict[str, int] | None = None) -> None:
        self.entries = entries
        self.samples = {e.name: int((saved or {}).get(e.name, 0)) for e in entries}

    def add(self, batch: dict[str, Any], world: int = 1) -> None:
        self.samples[batch["dataset"]] += len(batch["key"]) * world

    def state(self) -> dict[str, Any]:
        total = sum(self.samples.values()) or 1
        weights = sum(e.weight for e in self.entries)
        return {"datasets": [e.describe() for e in self.entries], "samples": dict(self.samples),
                "proportions": {n: c / total for n, c in self.samples.items()},
                "weights": {e.name: e.weight / weights for e in self.entries}}
