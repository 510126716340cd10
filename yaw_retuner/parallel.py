"""Independent offline tasks run in this process, or on a Dask cluster, with the same results.

A job (a replay over many bags, an evaluation over groups and methods, a calibration over windows) is a list of
tasks: one module-level function and the arguments of each task. Every task is seeded from its own identity (the
bag, the group, the chunk of windows), never from the order of completion, and the job assembles the results in
the order of the list, so the figures do not depend on how many workers ran them, nor on whether any ran.

`Tasks(None)` runs the list in order in this process and never imports Dask. `Tasks("local:N")` starts a
`dask.distributed.LocalCluster` of N single-thread worker processes on this machine; `Tasks("tcp://HOST:PORT")`
connects to a running scheduler (`dask scheduler` on one machine, `dask worker tcp://HOST:PORT` on each of the
others, every one with this package installed in the same environment). A worker that dies mid-task (killed, out
of memory) loses nothing: the scheduler runs its tasks again elsewhere (up to `distributed.scheduler.allowed-failures`
deaths per task, 3 by default). A task that raises is retried `retries` times, then its error ends the job.

One exception to "the same bits": the black-box workflow's prediction-error step (scipy's MINPACK,
`least_squares(method="lm")`) rounds with the memory addresses of its own work arrays, so on an ill-conditioned
window its last digits depend on the process's heap, serial runs included (measured: one E1 window's fit took one
of three values, 1e-7 apart, over six PYTHONHASHSEEDs of the same serial run). Its figures agree to 1e-6.
"""
from __future__ import annotations

import os
import re
import sys
from typing import Callable, Sequence

__all__ = ["Tasks", "check_scheduler", "chunks", "SchedulerError"]

_LOCAL = re.compile(r"local(?::(\d+))?")
_TCP = re.compile(r"tcp://[^\s/:]+:\d{1,5}")


class SchedulerError(ValueError):
    """A scheduler that cannot be used: malformed, unreachable, or Dask missing."""


def check_scheduler(text: str) -> str:
    """`text` if it names a scheduler this module can use: 'local', 'local:N' (N ≥ 1 worker processes) or
    'tcp://HOST:PORT' (a running `dask scheduler`); otherwise SchedulerError saying what is accepted."""
    m = _LOCAL.fullmatch(text)
    if m and (m.group(1) is None or int(m.group(1)) >= 1):
        return text
    if _TCP.fullmatch(text) and 0 < int(text.rsplit(":", 1)[1]) < 65536:
        return text
    raise SchedulerError(f"scheduler {text!r}: expected local, local:N (N >= 1 worker processes) or "
                         "tcp://HOST:PORT of a running `dask scheduler`")


def chunks(n: int, size: int) -> list[slice]:
    """[0, n) cut into consecutive slices of `size` (the last one shorter)."""
    if size < 1:
        raise ValueError(f"chunk size must be >= 1, got {size}")
    return [slice(a, min(a + size, n)) for a in range(0, n, size)]


def _one_thread(fn: Callable, *arguments):
    """A task with BLAS on one thread, as the serial run computes and as a worker shares its machine."""
    from threadpoolctl import threadpool_limits
    with threadpool_limits(1):
        return fn(*arguments)


class Tasks:
    """Context manager running lists of independent tasks; `scheduler` None: in this process, in order."""

    def __init__(self, scheduler: str | None = None, retries: int = 1, progress: bool = True) -> None:
        self.scheduler = None if scheduler is None else check_scheduler(scheduler)
        self.retries = retries
        self.progress = progress
        self.client = None
        self._cluster = None
        self._config = None

    def __enter__(self) -> "Tasks":
        if self.scheduler is None:
            return self
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as e:                            # pragma: no cover - Dask is in requirements.txt
            raise SchedulerError(f"--scheduler needs dask.distributed ({e}); install requirements.txt") from None
        m = _LOCAL.fullmatch(self.scheduler)
        import dask
        # The workers' statistical profiler samples every thread every 10 ms: CPU the tasks need on a full machine
        # (measured: 7 % more time inside the tasks with it on 2 busy cores). Passed to the workers a local
        # cluster starts; a remote worker takes DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False (fleet.md).
        self._config = dask.config.set({"distributed.worker.profile.enabled": False})
        try:
            if m:
                n = int(m.group(1) or os.cpu_count() or 1)
                # One thread per worker process: the tasks are NumPy/torch work that holds the GIL in parts, and
                # the serial run's arithmetic is single-threaded too (Dask's nanny sets OMP/MKL/BLAS threads to 1).
                self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                             dashboard_address="127.0.0.1:0")
                self.client = Client(self._cluster)
            else:
                self.client = Client(self.scheduler, timeout="10s")
        except OSError as e:
            self.close()
            raise SchedulerError(f"scheduler {self.scheduler}: cannot connect ({e})") from None
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        import logging
        log = logging.getLogger("distributed")
        level = log.level
        log.setLevel(logging.CRITICAL)     # a heartbeat cut by the shutdown is logged as an error: it is none
        try:
            if self.client is not None:
                self.client.close()
                self.client = None
            if self._cluster is not None:
                self._cluster.close()
                self._cluster = None
        finally:
            log.setLevel(level)
            if self._config is not None:
                self._config.__exit__(None, None, None)
                self._config = None

    def map(self, fn: Callable, arguments: Sequence[tuple], desc: str = "tasks", unit: str = "task",
            done: Callable | None = None, cost: Sequence[float] | None = None) -> list:
        """[fn(*a) for a in arguments] (each with BLAS on one thread), in that order whatever ran them; a progress
        bar on stderr over the tasks;
        `done(i, result)` is called as each task finishes (in completion order on a cluster). `cost`: each task's
        expected work; a cluster starts the costliest first, so that no long task is left to run alone at the
        end."""
        from tqdm import tqdm
        bar = tqdm(total=len(arguments), desc=desc, unit=unit, file=sys.stderr, leave=False, delay=1.0,
                   disable=not self.progress)
        try:
            if self.client is None:
                out = []
                for i, a in enumerate(arguments):
                    out.append(_one_thread(fn, *a))
                    bar.update(1)
                    if done is not None:
                        done(i, out[-1])
                return out
            from dask.distributed import as_completed
            rank = [0] * len(arguments)
            if cost is not None:
                for r, i in enumerate(sorted(range(len(arguments)), key=lambda i: cost[i])):
                    rank[i] = r                             # Dask runs higher priorities first
            futures = [self.client.submit(_one_thread, fn, *a, pure=False, retries=self.retries, priority=p)
                       for a, p in zip(arguments, rank)]
            index = {f.key: i for i, f in enumerate(futures)}
            try:
                for f in as_completed(futures):
                    result = f.result()                     # raises the task's error (after its retries)
                    bar.update(1)
                    if done is not None:
                        done(index[f.key], result)
                return self.client.gather(futures)
            except BaseException:
                self.client.cancel(futures)
                raise
        finally:
            bar.close()
