"""A small task graph on worker processes: dependencies respected, longest critical path first.

The main job is one such graph (``docs/architecture.md``, "The main job's
schedule"): the two trainings and the evaluation units are :class:`Task` objects,
and a unit needs the trainings of the models it loads. :func:`run_graph` keeps
every worker busy while a task is ready: whenever a worker is free it starts
the ready task with the longest critical path (its cost plus the longest chain
of tasks waiting on it), so the chain that ends last starts first.

A task may have a cached result (``lookup``, asked once its dependencies are
done): it then completes at once, in this process. Results come back to this
process (``done``) as tasks finish, in the order they finish.

With ``processes <= 1`` every task runs here, one after the other, in the same
priority order. With more, the workers are spawned processes (no forked torch
state), started when the first task that needs one is dispatched; the last
task of a graph with no worker yet runs here (no process is spawned for it).

A task that fails stops the graph: no further task starts, the ones running
finish (their results are delivered), and the first error is raised here. A
``KeyboardInterrupt`` (Ctrl-C reaches the workers as well as this process) is raised
once every running task has ended, with what each interrupted task said (a training
names the checkpoint it wrote).
"""

from __future__ import annotations

import contextlib
import heapq
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field


@dataclass
class Task:
    """One node of the graph."""

    name: str
    """Unique name (dependencies refer to it)."""
    fn: Callable
    """Module-level function run in a worker as ``fn(*args)`` (it and ``args`` are pickled)."""
    args: tuple = ()
    """Arguments of ``fn``."""
    needs: tuple[str, ...] = ()
    """Names of the tasks that must finish first."""
    cost: float = 1.0
    """Estimated seconds (only the order of the estimates matters)."""
    local: Callable[[], object] | None = None
    """How to run it in this process (default: ``fn(*args)``)."""
    lookup: Callable[[], object] | None = None
    """A cached result, asked once the dependencies are done (None: run the task)."""
    done: Callable[[object], None] | None = None
    """Called here with the result, cached or computed."""


@dataclass(frozen=True)
class TaskRecord:
    """When and where one task ran (seconds on the clock of :func:`run_graph`)."""

    name: str
    worker: int | None
    """Worker slot (0 .. workers-1); None: run in this process."""
    start: float
    end: float
    cached: bool = False


@dataclass
class GraphRun:
    """What :func:`run_graph` did: one record per task, in the order they ended."""

    workers: int
    """Worker slots the graph could use (1: it ran in this process)."""
    start: float
    end: float
    records: list[TaskRecord] = field(default_factory=list)

    @property
    def wall_s(self) -> float:
        return self.end - self.start

    def end_of(self, names: Sequence[str]) -> float | None:
        """When the last of ``names`` ended (None when none of them is in the graph)."""
        ends = [r.end for r in self.records if r.name in set(names)]
        return max(ends) if ends else None

    def busy_s(self) -> list[float]:
        """Seconds each worker slot was running a task (slot 0 also counts tasks run here)."""
        busy = [0.0] * max(1, self.workers)
        for r in self.records:
            if not r.cached:
                busy[r.worker or 0] += r.end - r.start
        return busy

    def utilisation(self) -> float:
        """Busy share of the workers over the graph's wall time (1.0: never idle)."""
        if self.wall_s <= 0:
            return 1.0
        return sum(self.busy_s()) / (len(self.busy_s()) * self.wall_s)

    def summary(self, origin: float) -> dict:
        """JSON-ready: wall time, busy time per worker, utilisation, each task's span.

        Times of the spans are seconds since ``origin`` (e.g. the job's start).
        """
        return {
            "workers": self.workers,
            "wall_s": self.wall_s,
            "busy_s": self.busy_s(),
            "utilisation": self.utilisation(),
            "tasks": [
                {
                    "task": r.name,
                    "worker": r.worker,
                    "start_s": r.start - origin,
                    "end_s": r.end - origin,
                    "cached": r.cached,
                }
                for r in sorted(self.records, key=lambda r: (r.start, r.name))
            ],
        }


def critical_paths(tasks: Sequence[Task]) -> dict[str, float]:
    """Each task's cost plus the longest chain of costs of the tasks that wait on it.

    Raises ``ValueError`` for a duplicate name, an unknown dependency or a cycle.
    """
    by_name: dict[str, Task] = {}
    for task in tasks:
        if task.name in by_name:
            raise ValueError(f"tasks: expected unique names, found {task.name!r} twice")
        by_name[task.name] = task
    waiting: dict[str, list[str]] = {name: [] for name in by_name}
    for task in tasks:
        for need in task.needs:
            if need not in by_name:
                raise ValueError(f"task {task.name!r}: needs {need!r}, which is not in the graph")
            waiting[need].append(task.name)
    paths: dict[str, float] = {}
    state: dict[str, int] = {}

    def visit(name: str) -> float:  # the graphs are small: plain recursion
        if state.get(name) == 1:
            raise ValueError(f"tasks: expected no cycle, found one through {name!r}")
        if name not in paths:
            state[name] = 1
            tail = max((visit(w) for w in waiting[name]), default=0.0)
            paths[name] = float(by_name[name].cost) + tail
            state[name] = 2
        return paths[name]

    for name in by_name:
        visit(name)
    return paths


class _TerminateAsInterrupt:
    """While a graph runs in the main thread: SIGTERM raises ``KeyboardInterrupt``, so
    that ``kill PID`` (or a scheduler's preemption) stops the workers' tasks as Ctrl-C
    does, trainings with their checkpoints, instead of leaving the workers running. An
    ignored SIGTERM stays ignored."""

    def __init__(self) -> None:
        self.fired = False
        self.installed = (
            threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN
        )
        if self.installed:
            self.previous = signal.signal(signal.SIGTERM, self._raise)

    def _raise(self, signum, frame) -> None:
        self.fired = True
        raise KeyboardInterrupt

    def close(self) -> None:
        if self.installed:  # a previous handler of None was installed from C: the default
            signal.signal(
                signal.SIGTERM, signal.SIG_DFL if self.previous is None else self.previous
            )
            self.installed = False


def _signal_workers(pool: ProcessPoolExecutor, signum: int) -> None:
    """Send ``signum`` to every live worker of ``pool``.

    ``concurrent.futures`` offers no public handle on its workers' processes (its
    ``shutdown`` waits for their tasks to finish, however long), hence ``_processes``.
    """
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        if process.is_alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(process.pid, signum)


def run_graph(
    tasks: Sequence[Task],
    *,
    processes: int = 2,
    initializer: Callable | None = None,
    initargs: tuple = (),
    log: Callable[[str], None] | None = None,
    prepare: Callable[[], None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> GraphRun:
    """Run ``tasks`` on ``processes`` workers (or here); see the module docstring.

    ``initializer(*initargs)`` runs once in each worker process. ``log`` gets
    one line per task started and finished. ``prepare()`` runs here once, the
    first time this process waits for its workers (e.g. to warm what the
    lookups compute, so that a worker that frees up is not kept waiting).
    """
    paths = critical_paths(tasks)
    order = {task.name: i for i, task in enumerate(tasks)}
    by_name = {task.name: task for task in tasks}
    missing = {task.name: set(task.needs) for task in tasks}
    waiting: dict[str, list[str]] = {name: [] for name in by_name}
    for task in tasks:
        for need in task.needs:
            waiting[need].append(task.name)
    run = GraphRun(workers=1, start=clock(), end=0.0)
    ready: list[tuple[float, int, str]] = []
    finished: set[str] = set()
    say = log or (lambda message: None)

    def complete(name: str, result) -> None:
        task = by_name[name]
        if task.done is not None:
            task.done(result)
        finished.add(name)
        for other in waiting[name]:
            missing[other].discard(name)
            if not missing[other]:
                make_ready(other)

    def make_ready(name: str) -> None:
        task = by_name[name]
        if task.lookup is not None:
            t = clock()
            cached = task.lookup()
            if cached is not None:
                run.records.append(TaskRecord(name, None, t, clock(), cached=True))
                complete(name, cached)
                return
        heapq.heappush(ready, (-paths[name], order[name], name))

    pool: ProcessPoolExecutor | None = None
    running: dict[Future, tuple[str, int, float]] = {}
    free: list[int] = []
    error: BaseException | None = None
    stopped: list[str] = []  # "task: its message", for each task a signal stopped

    def note_failure(name: str, e: BaseException) -> None:
        nonlocal error
        error = error or e
        if isinstance(e, KeyboardInterrupt) and str(e):
            stopped.append(f"{name}: {e}")

    terminate = _TerminateAsInterrupt()
    try:
        for task in tasks:
            if not task.needs:
                make_ready(task.name)
        while ready or running:
            while ready and (free or pool is None) and error is None:
                _, _, name = heapq.heappop(ready)
                task = by_name[name]
                alone = pool is None and len(finished) == len(tasks) - 1
                if processes <= 1 or alone:  # here, one after the other
                    say(f"start {name}")
                    t = clock()
                    result = task.local() if task.local is not None else task.fn(*task.args)
                    run.records.append(TaskRecord(name, None, t, clock()))
                    say(f"done {name} ({clock() - t:.0f} s)")
                    complete(name, result)
                    continue
                if pool is None:
                    run.workers = min(processes, len(tasks) - len(finished))
                    free = list(range(run.workers))
                    pool = ProcessPoolExecutor(
                        max_workers=run.workers,
                        mp_context=multiprocessing.get_context("spawn"),
                        initializer=initializer,
                        initargs=initargs,
                    )
                slot = free.pop(0)
                say(f"start {name} (worker {slot + 1})")
                running[pool.submit(task.fn, *task.args)] = (name, slot, clock())
            if not running:
                break
            if prepare is not None:
                prepare()
                prepare = None
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in sorted(done, key=lambda f: running[f][2]):
                name, slot, t = running.pop(future)
                free.append(slot)
                free.sort()
                try:
                    result = future.result()
                except BaseException as e:  # the first error is raised once the others finish
                    note_failure(name, e)
                    say(f"failed {name} (worker {slot + 1})")
                    continue
                run.records.append(TaskRecord(name, slot, t, clock()))
                say(f"done {name} (worker {slot + 1}, {clock() - t:.0f} s)")
                complete(name, result)
            if error is not None and running:
                say(f"waiting for {len(running)} running task(s) to finish")
    except KeyboardInterrupt as e:
        # Ctrl-C in a terminal reaches the workers too, a signal sent to this process
        # alone (kill -INT, or SIGTERM: see _TerminateAsInterrupt) does not: pass it on,
        # so that their tasks end now (a training after writing its checkpoint) and what
        # each says is collected below, instead of this process waiting for them to finish
        error = error or e
        if pool is not None:  # the signal this process got (SIGTERM's own handler says)
            _signal_workers(pool, signal.SIGTERM if terminate.fired else signal.SIGINT)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        terminate.close()
    run.end = clock()
    for future, (name, _, _) in running.items():
        if future.done() and not future.cancelled() and future.exception() is not None:
            note_failure(name, future.exception())
    if isinstance(error, KeyboardInterrupt) and stopped:
        raise type(error)("\n  ".join(["", *stopped])) from error
    if error is not None:
        raise error
    if len(finished) != len(tasks):  # cannot happen for a checked acyclic graph
        raise RuntimeError(f"tasks never ran: {sorted(set(by_name) - finished)}")
    return run


__all__ = ["GraphRun", "Task", "TaskRecord", "critical_paths", "run_graph"]
