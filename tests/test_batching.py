"""The grouped batch sampler: batch composition, fallbacks, determinism, exact resume, disjoint DDP ranks."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from vlcdata.sources.toy import write_toy_dataset
from vlcmodel.data.batching import BatchSettings, GroupedBatcher, consecutive_batches, group_of
from vlcmodel.data.streams import StreamSettings, training_stream


def _items(tasks: int, successes: int, failures: int, seed: int = 0, group: bool = False) -> list:
    metas = []
    for t in range(tasks):
        for i in range(successes):
            metas.append({"key": f"t{t}-s{i}", "task": f"t{t}", "success": True, "caption": f"do {t}",
                          "group": f"g{t}" if group else None})
        for i in range(failures):
            metas.append({"key": f"t{t}-f{i}", "task": f"t{t}", "success": False, "caption": None,
                          "group": f"g{t}" if group else None})
    order = np.random.default_rng(seed).permutation(len(metas))
    return [(metas[i], 4, None, 0) for i in order]


def _composition(batch: list) -> Counter:
    return Counter((m["task"], m["success"]) for m, *_ in batch)


def test_every_batch_holds_four_tasks_with_two_successes_and_two_failures_each():
    items = _items(tasks=10, successes=8, failures=8)
    batches = list(GroupedBatcher(16, BatchSettings(successes=2, failures=2, buffer=64), seed=0)(iter(items)))
    assert sum(len(b) for b in batches) == len(items)  # nothing lost, nothing repeated
    assert sorted(m["key"] for b in batches for m, *_ in b) == sorted(m["key"] for m, *_ in items)
    full = [b for b in batches if len(b) == 16]
    grouped = [b for b in full if set(_composition(b).values()) == {2} and len(_composition(b)) == 8]
    # all but the end-of-stream flush are exactly 4 tasks x (2 successes + 2 failures)
    assert len(grouped) >= len(batches) - 2
    for b in grouped:
        assert len({m["task"] for m, *_ in b}) == 4


def test_random_batches_are_consecutive_items():
    items = _items(tasks=5, successes=4, failures=4)
    batches = list(consecutive_batches(iter(items), 16))
    assert [len(b) for b in batches] == [16, 16, 8]
    assert [x for b in batches for x in b] == items


def test_without_failures_grouped_falls_back_to_consecutive_batches():
    items = _items(tasks=6, successes=10, failures=0)
    settings = BatchSettings(successes=2, failures=2, buffer=32)
    batches = list(GroupedBatcher(16, settings, seed=0)(iter(items)))
    assert [x for b in batches for x in b] == items  # the buffer only delays: same order, same batches


def test_the_group_key_is_the_scene_group_when_the_source_records_one():
    assert group_of({"task": "push", "group": "vlmbench_push_variation3"}) == "group:vlmbench_push_variation3"
    assert group_of({"task": "reach-v3", "group": None}) == "task:reach-v3"
    items = _items(tasks=8, successes=4, failures=4, group=True)
    batches = list(GroupedBatcher(8, BatchSettings(successes=1, failures=1, buffer=64), seed=3)(iter(items)))
    first = _composition(batches[0])
    assert len(first) == 8 and set(first.values()) == {1}  # 4 groups x (1 success + 1 failure)


def test_same_seed_same_batches_other_seed_other_batches():
    items = _items(tasks=10, successes=6, failures=6)
    settings = BatchSettings(buffer=48)

    def keys(seed):
        return [[m["key"] for m, *_ in b] for b in GroupedBatcher(16, settings, seed=seed)(iter(items))]

    assert keys(1) == keys(1)
    assert keys(1) != keys(2)


def test_settings_reject_bad_values():
    with pytest.raises(ValueError, match="batch sampler"):
        BatchSettings(sampler="smart")
    with pytest.raises(ValueError, match="group takes 6"):
        GroupedBatcher(4, BatchSettings(successes=3, failures=3), seed=0)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("toyb")
    return [str(p) for p in write_toy_dataset(root, episodes=64, shards=4, seed=0, size=32)]


def _stream_keys(urls, start, n, **kw):
    stream = training_stream("shards", urls, StreamSettings(image_size=32, train=True, augment=False), 8,
                             shuffle_buffer=16, start_batches=start, batching=BatchSettings(buffer=32), **kw)
    out = []
    for batch in stream:
        out.append(batch["key"])
        if len(out) == n:
            break
    return out


def test_a_resumed_stream_continues_with_exactly_the_batches_that_followed(shards):
    full = _stream_keys(shards, 0, 12)  # 12 batches of 8 out of 64 episodes: crosses an epoch boundary
    assert _stream_keys(shards, 5, 7) == full[5:]
    first = full[0]
    tasks = Counter(k.split("_")[-1].rsplit("-", 2)[0] for k in first)
    assert len(tasks) == 2 and set(tasks.values()) == {4}  # 2 toy tasks x (2 successes + 2 failures)


def test_ranks_read_disjoint_shards_with_the_grouped_sampler(shards, monkeypatch):
    keys = []
    for rank in range(2):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        keys.append({k for b in _stream_keys(shards, 0, 4) for k in b})
    assert keys[0] and keys[1] and not keys[0] & keys[1]
