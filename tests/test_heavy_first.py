"""``conftest.heavy_first``: with xdist's own work-stealing scheduler as the oracle, each of the longest
tests is the first one a worker receives, longest first, whatever the number of workers; nothing is
lost, repeated or reordered otherwise."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import pytest
from xdist.scheduler import WorkStealingScheduling

_spec = importlib.util.spec_from_file_location("root_conftest", Path(__file__).resolve().parents[1] / "conftest.py")
root_conftest = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(root_conftest)


class _Item:
    """Stands in for a pytest item: a name and an optional ``heavy(minutes=...)`` mark."""

    def __init__(self, name: str, minutes: float | None = None) -> None:
        self.nodeid = name
        self._mark = None if minutes is None else SimpleNamespace(kwargs={"minutes": minutes})

    def get_closest_marker(self, name: str):
        return self._mark if name == "heavy" else None


class _Node:
    """A worker as the scheduler sees it; records the test indices it is sent."""

    def __init__(self, k: int) -> None:
        self.gateway = SimpleNamespace(id=f"gw{k}")
        self.shutting_down = False
        self.sent: list[int] = []

    def send_runtest_some(self, indices) -> None:
        self.sent += list(indices)

    def send_steal(self, indices) -> None:  # pragma: no cover - not reached before the first tests finish
        raise AssertionError("no stealing expected at the start")

    def shutdown(self) -> None:
        self.shutting_down = True


def _blocks(order: list[_Item], workers: int) -> list[list[str]]:
    config = SimpleNamespace(getvalue=lambda name: [f"{workers}*popen"] if name == "tx" else None)
    sched = WorkStealingScheduling(config)
    nodes = [_Node(k) for k in range(workers)]
    ids = [it.nodeid for it in order]
    for node in nodes:
        sched.add_node(node)
    for node in nodes:
        sched.add_node_collection(node, ids)
    sched.schedule()
    return [[ids[i] for i in node.sent] for node in nodes]


def _first_tests(order: list[_Item], workers: int) -> list[str]:
    return [block[0] for block in _blocks(order, workers)]


@pytest.mark.parametrize("workers", [2, 3, 4])
@pytest.mark.parametrize("n", [12, 40, 1161])
def test_each_worker_starts_with_one_of_the_longest(workers, n):
    items = [_Item(f"t{i}") for i in range(n)]
    # heavy tests scattered through the collection, as they are in the suite (different modules)
    minutes = {n - 1: 19.0, n // 3: 13.0, 2: 2.6, n // 2 + 1: 1.8}
    assert len(minutes) == 4
    for pos, m in minutes.items():
        items[pos] = _Item(f"heavy{m}", m)
    before = _first_tests(items, workers)
    order = root_conftest.heavy_first(items, workers)
    assert sorted(it.nodeid for it in order) == sorted(it.nodeid for it in items)
    longest = [f"heavy{m}" for m in sorted(minutes.values(), reverse=True)][:workers]
    assert _first_tests(order, workers) == longest
    assert before != longest  # the collection order alone did not do it
    light = [it.nodeid for it in items if not it.nodeid.startswith("heavy")]
    assert [it.nodeid for it in order if not it.nodeid.startswith("heavy")] == light


def test_the_longest_test_gets_a_worker_to_itself_and_the_others_share():
    """Longest-processing-time assignment: with 19, 13, 2.6 and 1.8 minutes on two workers the 19-minute
    test's worker gets no other heavy test (13 + 2.6 + 1.8 = 17.4 < 19); on three workers the third
    one takes 2.6 and then 1.8."""
    items = [_Item(f"t{i}") for i in range(60)]
    for pos, m in {5: 1.8, 17: 19.0, 33: 2.6, 50: 13.0}.items():
        items[pos] = _Item(f"heavy{m}", m)

    def heavy_per_worker(workers):
        return [[t for t in block if t.startswith("heavy")]
                for block in _blocks(root_conftest.heavy_first(items, workers), workers)]

    assert heavy_per_worker(2) == [["heavy19.0"], ["heavy13.0", "heavy2.6", "heavy1.8"]]
    assert heavy_per_worker(3) == [["heavy19.0"], ["heavy13.0"], ["heavy2.6", "heavy1.8"]]


def test_one_worker_or_no_heavy_test_keeps_the_order():
    items = [_Item(f"t{i}") for i in range(10)]
    assert root_conftest.heavy_first(items, 4) == items
    items[5] = _Item("h", 3.0)
    assert root_conftest.heavy_first(items, 1) == items
