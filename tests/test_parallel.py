"""Independent work on threads (mri_anatomy._parallel): the loop's results, in its order, with
its exceptions, and never all of a long list's results held at once."""

from __future__ import annotations

import threading
import time

import pytest

from mri_anatomy import _parallel
from mri_anatomy._parallel import thread_imap, thread_map


def test_results_come_in_the_items_order_whatever_finishes_first(monkeypatch):
    monkeypatch.setattr(_parallel.os, "cpu_count", lambda: 4)

    def slow_first(x):
        time.sleep(0.02 if x == 0 else 0.0)
        return x * x

    assert thread_map(slow_first, range(9)) == [x * x for x in range(9)]
    assert thread_map(slow_first, []) == []


def test_an_exception_is_raised_as_the_loop_would(monkeypatch):
    monkeypatch.setattr(_parallel.os, "cpu_count", lambda: 2)

    def fails_at_three(x):
        if x == 3:
            raise ValueError("three")
        return x

    with pytest.raises(ValueError, match="three"):
        thread_map(fails_at_three, range(6))


def test_no_more_than_two_results_a_thread_wait_to_be_taken(monkeypatch):
    monkeypatch.setattr(_parallel.os, "cpu_count", lambda: 2)
    lock, started = threading.Lock(), []

    def job(x):
        with lock:
            started.append(x)
        return x

    taken = []
    for x in thread_imap(job, range(20)):
        with lock:
            ahead = len(started) - len(taken)
        assert ahead <= 4                                  # 2 per thread, 2 threads
        taken.append(x)
    assert taken == list(range(20))


def test_one_core_runs_in_the_calling_thread(monkeypatch):
    monkeypatch.setattr(_parallel.os, "cpu_count", lambda: 1)
    assert thread_map(lambda x: threading.current_thread() is threading.main_thread(),
                      range(3)) == [True] * 3
