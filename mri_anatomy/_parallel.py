"""Independent pieces of work on every core, by threads: the stages' heavy parts (winding
numbers, distance transforms, k-d trees, NumPy's large operations) release the GIL."""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

__all__ = ["thread_imap", "thread_map"]

T = TypeVar("T")
R = TypeVar("R")


def _workers(n_items: int) -> int:
    return min(n_items, os.cpu_count() or 1)


def thread_map(fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
    """``[fn(x) for x in items]``, computed on a pool of one thread per core (the calling
    thread alone for one item or on one core). The results are the same as in a loop when
    each ``fn(x)`` depends on ``x`` alone; an exception is raised as the loop would."""
    return list(thread_imap(fn, items))


def thread_imap(fn: Callable[[T], R], items: Iterable[T]) -> Iterator[R]:
    """``fn(x)`` for each of ``items``, in their order, computed as :func:`thread_map`
    computes them but with no more than two per thread done and not yet taken: results as
    large as a scan's grid are not all held at once."""
    items = list(items)
    workers = _workers(len(items))
    if workers <= 1:
        yield from (fn(x) for x in items)
        return
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: deque = deque()
        for x in items:
            pending.append(pool.submit(fn, x))
            if len(pending) >= 2 * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
