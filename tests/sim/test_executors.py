"""How executors group shards into tasks (falldata.sim.executors.TaskGroups)."""

from __future__ import annotations

import pytest

from falldata.sim.executors import MAX_SHARDS_PER_TASK, TaskGroups

pytestmark = pytest.mark.unit


def _sizes(total, workers):
    groups, handed, sizes = TaskGroups(total, workers), iter(range(10_000)), []

    def next_shards(capacity):
        for _ in range(capacity):
            shard = next(handed)
            if total is not None and shard >= total:
                return
            yield shard, None
    while len(sizes) < 50 and (tasks := groups.take(next_shards)):
        sizes.append(len(tasks))
    return sizes


def test_one_worker_takes_up_to_the_maximum_and_the_rest():
    assert _sizes(10, 1) == [MAX_SHARDS_PER_TASK, MAX_SHARDS_PER_TASK, 2]
    assert _sizes(2, 1) == [2]


def test_several_workers_end_on_single_shards_and_cover_every_shard_once():
    sizes = _sizes(16, 2)
    assert sizes[0] == MAX_SHARDS_PER_TASK and sizes[-4:] == [1, 1, 1, 1]
    assert sizes == sorted(sizes, reverse=True) and sum(sizes) == 16
    # Too few shards for two tasks per worker: one shard per task, as before grouping.
    assert _sizes(6, 2) == [1] * 6


def test_unknown_total_goes_one_shard_at_a_time():
    assert _sizes(None, 1)[:5] == [1] * 5
