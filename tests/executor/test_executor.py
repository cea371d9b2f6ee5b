"""The one worker pool (ltdata/executor/local.py): ordered results with a bounded look-ahead, lazy input,
a lost worker reported for its item, the start method, and the share of the cores a worker's task is told."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from ltdata.errors import LtdataError
from ltdata.executor import LocalExecutor, WorkerLost, fork_if_available, task_cpus
from ltdata.stages.ingest import ingest
from ltdata.stages.publish import publish
from tests.support.pipelines import small_pipeline


def _square_slowly(x: int) -> int:
    time.sleep(0.02 * (x % 3))  # finishing out of order
    return x * x


def _cpus_told(x: int) -> float | None:
    return task_cpus()


def _die_on_3(x: int) -> int:
    if x == 3:
        os._exit(9)
    return x


@pytest.mark.parametrize("workers", [1, 3])
def test_map_ordered_keeps_input_order_and_takes_items_lazily(workers):
    pulled = []

    def items():
        for i in range(12):
            pulled.append(i)
            yield i

    ex = LocalExecutor(workers, start_method=fork_if_available())
    out = []
    for value in ex.map_ordered(_square_slowly, items(), lookahead=2):
        if not out:
            assert len(pulled) <= 2  # at most `lookahead` items handed out before the first result
        out.append(value)
    assert out == [i * i for i in range(12)] and pulled == list(range(12))
    assert sorted(ex.map_unordered(_square_slowly, range(7))) == [i * i for i in range(7)]


def test_a_lost_worker_is_reported_for_its_item_in_its_place():
    ex = LocalExecutor(2, start_method=fork_if_available())
    out = list(ex.map_ordered(_die_on_3, range(6), on_failure=lambda item, why: ("lost", item, why)))
    assert out[:3] == [0, 1, 2] and out[4:] == [4, 5]
    assert out[3][:2] == ("lost", 3) and "exit code 9" in out[3][2]
    with pytest.raises(WorkerLost, match="lost its worker"):
        list(ex.map_ordered(_die_on_3, range(6)))


def test_an_unknown_start_method_is_a_clear_error():
    with pytest.raises(LtdataError, match="start method 'teleport'"):
        LocalExecutor(2, start_method="teleport")


def test_only_a_task_in_a_worker_process_is_told_its_share_of_the_cores():
    assert list(LocalExecutor(1).map_unordered(_cpus_told, range(3))) == [None] * 3  # the caller's own process
    share = max(1, (os.cpu_count() or 1) // 3)
    told = list(LocalExecutor(3, start_method=fork_if_available()).map_unordered(_cpus_told, range(4)))
    assert told == [share] * 4
    assert task_cpus() is None  # and the caller never is


class _Recording(LocalExecutor):
    """One in-process worker that notes what the stage asked of it, in order (the paths it asked to be
    checked, then each fan-out)."""

    def __init__(self):
        super().__init__(1)
        self.calls: list[tuple] = []

    def check_paths(self, readable=(), writable=()):
        self.calls.append(("check", [Path(p) for p in readable], [Path(p) for p in writable]))

    def map_unordered(self, fn, items, **kw):
        self.calls.append(("map", fn.__name__))
        yield from super().map_unordered(fn, items, **kw)

    def map_ordered(self, fn, items, **kw):
        self.calls.append(("map", fn.__name__))
        yield from super().map_ordered(fn, items, **kw)


def test_stages_have_their_paths_checked_before_any_fan_out(raw_corpus, tmp_path):
    raw, _ = raw_corpus
    ex = _Recording()
    ingest(raw, tmp_path / "store", small_pipeline(), executor=ex, qa_plots=False)
    assert ex.calls[0] == ("check", [raw.resolve()], [tmp_path / "store"])
    assert [c[0] for c in ex.calls[1:]] == ["map"] and ex.calls[1][1] == "sync_episode"
    ex.calls.clear()
    publish(tmp_path / "store", tmp_path / "ds", small_pipeline(**{"publish.layout": "collect"}), executor=ex)
    assert ex.calls == [("check", [(tmp_path / "store").resolve()], [(tmp_path / "ds").resolve()]),
                        ("map", "publish_source")]
