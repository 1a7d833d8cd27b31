"""The stages of a run as they go: which one is running, how long each took, and the most memory
each held.

:class:`Stages` is handed to :func:`mri_anatomy.pipeline.run` (``progress=``). Each stage is a
``with stages.stage("segment", "segmenting skin and fat"):`` block; while it runs, a sampling
thread reads the process's resident memory (every 20 ms, from ``/proc/self/statm``; elsewhere
the high-water mark), so that each stage's own peak is known, not only the run's. When shown, the
stages advance one bar (tqdm: one updating line on a terminal's stderr, a widget in a notebook),
never a line per stage.
"""

from __future__ import annotations

import contextlib
import os
import resource
import sys
import threading
import time
from collections.abc import Iterator

__all__ = ["Stages", "in_notebook", "resident_mb"]

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def resident_mb() -> float:
    """This process's resident memory now (MiB); where ``/proc`` is absent, its peak so far."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * _PAGE / 2 ** 20
    except (OSError, IndexError, ValueError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 2 ** 20 if sys.platform == "darwin" else peak / 1024


def in_notebook() -> bool:
    """Whether this runs in a Jupyter kernel (where progress shows as a widget)."""
    shell = sys.modules.get("IPython")
    try:
        return shell is not None and \
            type(shell.get_ipython()).__name__ == "ZMQInteractiveShell"
    except AttributeError:
        return False


def _bar_class():
    """tqdm's widget in a notebook that has ipywidgets; elsewhere its text bar, one updating
    line (``tqdm.auto`` would take the same text bar in a notebook without ipywidgets, but
    print a warning into the cell's output first)."""
    if in_notebook():
        try:
            import ipywidgets  # noqa: F401
        except ImportError:
            pass
        else:
            from tqdm.notebook import tqdm
            return tqdm
    from tqdm.std import tqdm
    return tqdm


class _Sampler:
    """The largest resident memory seen between ``start`` and ``stop``."""

    def __init__(self, interval_s: float = 0.02):
        self.interval_s = interval_s
        self.peak = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.peak = resident_mb()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="mri_anatomy-memory",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.peak = max(self.peak, resident_mb())

    def stop(self) -> float:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.peak = max(self.peak, resident_mb())
        return self.peak


class Stages:
    """Times and peak memory of a run's stages, shown as one progress bar when ``show``.

    Parameters
    ----------
    show : bool or "auto"
        Draw the bar: ``"auto"`` in a notebook, or on a terminal's stderr (``file``).
    total : int, optional
        How many stages the run will have (the bar's length); more may come.
    file : text stream
        Where a terminal bar goes (stderr).
    """

    def __init__(self, show: bool | str = "auto", *, total: int | None = None, file=None):
        self.file = sys.stderr if file is None else file
        if show == "auto":
            show = in_notebook() or bool(getattr(self.file, "isatty", lambda: False)())
        self.show = bool(show)
        self.records: list[dict] = []
        self._bar = None
        self._total = total

    def expect(self, more: int) -> None:
        """Say that ``more`` stages are still to come (the bar's length)."""
        self._total = max(self._total or 0, len(self.records) + more)
        if self._bar is not None:
            self._bar.total = self._total

    def _draw(self, label: str) -> None:
        if not self.show:
            return
        if self._bar is None:
            self._bar = _bar_class()(total=self._total, desc=label, file=self.file, unit="stage",
                             initial=len(self.records), leave=False, dynamic_ncols=True,
                             bar_format="{desc} {bar} {n_fmt}/{total_fmt} [{elapsed}]")
        if self._bar.total is not None and len(self.records) >= self._bar.total:
            self._bar.total = len(self.records) + 1
        self._bar.set_description_str(label, refresh=True)

    @contextlib.contextmanager
    def stage(self, key: str, label: str | None = None) -> Iterator[None]:
        """Time ``key`` and its peak memory; ``label`` is what the bar says meanwhile."""
        self._draw(label or key)
        sampler = _Sampler()
        sampler.start()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            peak = sampler.stop()
            self.records.append({"stage": key, "seconds": round(time.perf_counter() - t0, 3),
                                 "peak_mb": round(peak, 1)})
            if self._bar is not None:
                self._bar.update(1)

    def close(self) -> None:
        """Take the bar off the screen (the records stay)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def table(self) -> str:
        """The records as a table: stage, seconds, peak resident memory."""
        width = max([len(r["stage"]) for r in self.records] + [5])
        lines = [f"{'stage':<{width}}  {'seconds':>8}  {'peak MiB':>9}"]
        lines += [f"{r['stage']:<{width}}  {r['seconds']:>8.2f}  {r['peak_mb']:>9.0f}"
                  for r in self.records]
        total = sum(r["seconds"] for r in self.records)
        peak = max([r["peak_mb"] for r in self.records] + [0.0])
        lines.append(f"{'total':<{width}}  {total:>8.2f}  {peak:>9.0f}")
        return "\n".join(lines)
