"""The one worker pool (ltdata/executor/local.py): ordered results with a bounded look-ahead, lazy input,
a lost worker reported for its item, and the start method."""

from __future__ import annotations

import os
import time

import pytest

from ltdata.errors import LtdataError
from ltdata.executor import LocalExecutor, WorkerLost, fork_if_available


def _square_slowly(x: int) -> int:
    time.sleep(0.02 * (x % 3))  # finishing out of order
    return x * x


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
