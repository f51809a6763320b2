"""One worker thread for steering and play, where the newest interaction wins.

The web server's event loop must never wait on JAX, and a person dragging the mouse sends
requests faster than a CPU can steer. (The server checks each request, and reads and writes trial
files, on a small thread pool before anything is submitted here: a check refuses a request
without replacing the waiting one.) :class:`LatestWins` runs jobs one at a time on its own
thread; jobs are grouped in lanes (``"steer"``, ``"play"``), and a lane holds at most one
waiting job: a newer submission replaces it, and the replaced job's future fails with
:class:`Superseded`. The job already running finishes (a compiled call cannot be interrupted).
"""

from __future__ import annotations

import concurrent.futures
import itertools
import threading
from typing import Callable, NamedTuple

__all__ = ["LatestWins", "Superseded"]


class Superseded(Exception):
    """A waiting job was replaced by a newer one in its lane before it ran.

    Attributes:
      generation: the replaced job's number.
      by: the number of the job that replaced it.
    """

    def __init__(self, generation: int, by: int):
        super().__init__(f"request #{generation} was superseded by the newer request #{by} before it ran.")
        self.generation, self.by = generation, by


class _Job(NamedTuple):
    generation: int
    fn: Callable
    future: concurrent.futures.Future


class LatestWins:
    """A single worker thread with one waiting slot per lane.

    Generations count submissions over all lanes, so a test can follow the order without
    timing. Among lanes with a waiting job the oldest runs first.

    Example:
      >>> w = LatestWins()
      >>> w.submit("steer", lambda: 1 + 1).result()
      2
      >>> w.close()
    """

    def __init__(self):
        self._cv = threading.Condition()
        self._waiting: dict[str, _Job] = {}
        self._counter = itertools.count(1)
        self._closed = False
        self.generation = 0
        self.running = None
        self.completed = 0
        self._thread = threading.Thread(target=self._loop, name="itps-app-worker", daemon=True)
        self._thread.start()

    def submit(self, lane: str, fn: Callable) -> concurrent.futures.Future:
        """Queues ``fn()`` in ``lane``; returns its future (fails with :class:`Superseded` if replaced)."""
        future = concurrent.futures.Future()
        with self._cv:
            if self._closed:
                raise RuntimeError("the worker is closed.")
            gen = self.generation = next(self._counter)
            future.generation = gen
            old = self._waiting.pop(lane, None)
            self._waiting[lane] = _Job(gen, fn, future)
            self._cv.notify_all()
        if old is not None:
            old.future.set_exception(Superseded(old.generation, gen))
        return future

    def waiting(self) -> dict:
        """``{lane: generation}`` of the jobs waiting to run."""
        with self._cv:
            return {k: j.generation for k, j in self._waiting.items()}

    def _loop(self):
        while True:
            with self._cv:
                while not self._waiting and not self._closed:
                    self._cv.wait()
                if self._closed and not self._waiting:
                    return
                lane = min(self._waiting, key=lambda k: self._waiting[k].generation)
                job = self._waiting.pop(lane)
                self.running = job.generation
            if job.future.set_running_or_notify_cancel():
                try:
                    job.future.set_result(job.fn())
                except BaseException as e:  # noqa: BLE001 -- handed to the awaiting request
                    job.future.set_exception(e)
            with self._cv:
                self.running = None
                self.completed += 1
                self._cv.notify_all()

    def close(self, wait: bool = True):
        """Stops taking jobs; the waiting ones still run."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if wait:
            self._thread.join()
