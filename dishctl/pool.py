"""Seeded jobs in spawned worker processes, results in job order, a lost worker replaced.

`SeededPool(workers, setup, setup_args, job, timeout_s=..., label=...)`: each worker calls
`setup(*setup_args)` once (build an env, load a policy and a model: the arguments travel pickled,
so they should be small specs such as file paths, not torch modules) and then `job(state, j)` for
every job `j` it is sent. A job is a tuple `(i, seed, *payload)`: `i` counts 0, 1, 2, ... and is the
order `run` yields results in, `seed` names the job in error messages. A job's result must depend
on its own tuple only (not on which worker ran it or what that worker ran before), so a run gives
the same results for any number of workers. With `workers == 1` everything runs in the calling
process, no pool at all (debuggers and tests see plain calls); the same `setup` and `job` run.

Failures: an exception inside `setup` or a job (a bad policy name, a corrupt checkpoint) is raised
in the parent once, never retried: a restart cannot fix it. A worker that dies (killed, out of
memory, a crash in C) or stays silent past `timeout_s` (longer while it starts) is replaced and its
job retried once on the fresh worker, the same job from the same seed; a job that loses its worker
twice stops the run with one line (DataError). Nothing waits without a bound. A state with a
`close()` method is closed when its worker stops.

Used by collect-rollouts (`dishctl.latent.collect`), evaluate and navigate (`dishctl.planning`).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
import traceback
from collections import deque
from multiprocessing.connection import wait
from typing import Any, Callable, Iterable, Iterator

from dishctl.errors import DataError

Job = tuple  # (i, seed, *payload)
Setup = Callable[..., Any]
JobFn = Callable[[Any, Job], Any]


class _SetupFailed:
    """The state of a worker whose setup raised: every job raises the error, which reaches the
    parent once (a Pool would restart a worker whose initializer raises, forever)."""

    def __init__(self, exc: BaseException):
        self.exc = exc


def _run_job(job_fn: JobFn, state: Any, job: Job) -> Any:
    if isinstance(state, _SetupFailed):
        raise state.exc
    return job_fn(state, job)


def _build(setup: Setup, args: tuple) -> Any:
    try:
        return setup(*args)
    except Exception as exc:  # noqa: BLE001  (raised by the first job, in the parent)
        return _SetupFailed(exc)


def _close(state: Any) -> None:
    close = getattr(state, "close", None)
    if callable(close) and not isinstance(state, _SetupFailed):
        close()


def _worker_main(conn: Any, setup: Setup, setup_args: tuple, job_fn: JobFn, label: str) -> None:
    """Loop of one pool worker: say ('ready',) once built, then receive a job (None: stop) and send
    ('ok', (i, result)) or ('error', i, exception, traceback)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it ends its workers
    state = _build(setup, setup_args)
    conn.send(("ready",))
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            break
        if job is None:
            break
        try:
            msg: tuple = ("ok", (job[0], _run_job(job_fn, state, job)))
        except Exception as exc:  # noqa: BLE001  (raised by the parent, once)
            msg = ("error", job[0], exc, traceback.format_exc())
        try:
            conn.send(msg)
        except Exception as exc:  # noqa: BLE001  (an exception that does not pickle: send its text)
            conn.send(("error", job[0], DataError(f"{label} worker: {type(exc).__name__}: {exc}"), ""))
    _close(state)


def core_count() -> int:
    """The cores this process may run on (its CPU affinity, which a container or `taskset` narrows;
    `os.cpu_count()` where there is none): the default number of workers."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def exit_reason(code: int | None) -> str:
    """A process's exit code in words ('killed by SIGKILL', 'exited with code 1')."""
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


class SeededPool:
    """`workers` spawned processes running `job(setup(*setup_args), j)`; `run(jobs)` yields
    (i, result) in job order (see the module docstring). Close it (or use it as a context manager)."""

    START_TIMEOUT_S = 300.0  # importing torch and building the env on a loaded machine: at least this

    def __init__(self, workers: int, setup: Setup, setup_args: tuple, job: JobFn, *, timeout_s: float,
                 label: str):
        if workers < 1:
            raise ValueError(f"{label}: workers must be >= 1, got {workers}")
        self.setup, self.setup_args, self.job_fn = setup, tuple(setup_args), job
        self.timeout_s, self.label = float(timeout_s), label
        self.restarts = 0
        self.in_process = workers == 1
        self._state: Any = None
        self.ctx = mp.get_context("spawn")
        self.workers: list[dict[str, Any]] = [] if self.in_process else [self._start() for _ in range(workers)]

    def __enter__(self) -> "SeededPool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def run(self, jobs: Iterable[Job]) -> Iterator[tuple[int, Any]]:
        """(i, result) for every job, in job order, as the workers finish them."""
        if self.in_process:
            yield from self._run_here(jobs)
        else:
            yield from self._run_pool(jobs)

    def _run_here(self, jobs: Iterable[Job]) -> Iterator[tuple[int, Any]]:
        if self._state is None:
            self._state = _build(self.setup, self.setup_args)
        for job in jobs:
            yield job[0], _run_job(self.job_fn, self._state, job)

    def _run_pool(self, jobs: Iterable[Job]) -> Iterator[tuple[int, Any]]:
        todo = iter(jobs)
        retry: deque[Job] = deque()
        lost: dict[int, str] = {}  # job -> how its first worker died
        ready: dict[int, Any] = {}
        next_i, exhausted = 0, False
        window = 2 * len(self.workers)  # results held out of order at most
        while True:
            exhausted = self._assign_idle(todo, retry, exhausted, next_i + window)
            busy = [w for w in self.workers if w["job"] is not None]
            if not busy:
                return
            wait([x for w in busy for x in (w["conn"], w["proc"].sentinel)], timeout=1.0)
            for w in busy:
                self._receive(w, ready, lost, retry)
            while next_i in ready:
                yield next_i, ready.pop(next_i)
                next_i += 1

    def _start(self) -> dict[str, Any]:
        parent, child = self.ctx.Pipe()
        p = self.ctx.Process(target=_worker_main, args=(child, self.setup, self.setup_args, self.job_fn, self.label),
                             daemon=True, name=f"dishctl-{self.label}")
        p.start()
        child.close()
        return {"proc": p, "conn": parent, "job": None, "since": 0.0, "ready": False}

    def _kill(self, w: dict[str, Any]) -> None:
        if w["proc"].is_alive():
            w["proc"].kill()
        w["proc"].join(5)
        w["conn"].close()

    def _assign_idle(self, todo: Iterator[Job], retry: deque, exhausted: bool, limit: int) -> bool:
        """Give every idle worker a job (see `_assign`); whether `todo` is now exhausted."""
        for w in self.workers:
            if w["job"] is None:
                exhausted = self._assign(w, todo, retry, exhausted, limit)
        return exhausted

    def _assign(self, w: dict[str, Any], todo: Iterator[Job], retry: deque, exhausted: bool, limit: int) -> bool:
        """Send an idle worker the next job below `limit` (a retry first); whether `todo` is now exhausted."""
        if not w["proc"].is_alive():  # died between jobs: nothing lost, a fresh one takes its place
            self._kill(w)
            self.restarts += 1
            w.update(self._start())
        job = retry.popleft() if retry else None
        if job is None and not exhausted:
            job = next(todo, None)
            exhausted = job is None
        if job is None or job[0] >= limit:
            if job is not None:
                retry.appendleft(job)
            return exhausted
        w["job"], w["since"] = job, time.monotonic()
        try:
            w["conn"].send(job)
        except OSError:
            pass  # it died just now: found below, and the job retried
        return exhausted

    def _receive(self, w: dict[str, Any], ready: dict[int, Any], lost: dict[int, str], retry: deque) -> None:
        """Act on a busy worker's message: started, a job done (into `ready`), or its exception (raised);
        without one, replace the worker if it died or timed out."""
        msg = self._poll(w)
        if msg is not None and msg[0] == "ready":
            w["since"], w["ready"] = time.monotonic(), True  # its job's time starts now
        elif msg is not None and msg[0] == "ok":
            i, result = msg[1]
            ready[i] = result
            w["job"] = None
        elif msg is not None:  # deterministic: the same would happen on any worker
            raise self._worker_error(w, msg)
        else:
            self._replace_if_lost(w, lost, retry)

    @staticmethod
    def _poll(w: dict[str, Any]) -> tuple | None:
        """The worker's next message, or None if it has none (or its pipe is closed)."""
        try:
            return w["conn"].recv() if w["conn"].poll() else None
        except (EOFError, OSError):
            return None

    def _worker_error(self, w: dict[str, Any], msg: tuple) -> BaseException:
        """The exception a worker sent, noted with the worker's pid and traceback."""
        exc = msg[2]
        if msg[3] and hasattr(exc, "add_note"):
            exc.add_note(f"in {self.label} worker pid {w['proc'].pid}:\n{msg[3]}")
        return exc

    def _replace_if_lost(self, w: dict[str, Any], lost: dict[int, str], retry: deque) -> None:
        """Replace a silent busy worker that died or ran past its time limit (longer before it is ready)."""
        limit = self.timeout_s if w["ready"] else max(self.timeout_s, self.START_TIMEOUT_S)
        if not w["proc"].is_alive():
            self._replace(w, exit_reason(w["proc"].exitcode), lost, retry)
        elif time.monotonic() - w["since"] > limit:
            self._replace(w, f"no answer within {limit:.0f} s" if w["ready"] else
                          f"not started within {limit:.0f} s", lost, retry)

    def _replace(self, w: dict[str, Any], why: str, lost: dict[int, str], retry: deque) -> None:
        job = w["job"]
        i = job[0]
        self._kill(w)
        if i in lost:
            raise DataError(f"{self.label}: episode {i} (seed {job[1]}) lost its worker twice ({lost[i]}, then "
                            f"{why}); stopped, nothing was written (--verbose shows the workers' own output)")
        lost[i] = why
        self.restarts += 1
        retry.appendleft(job)
        w.update(self._start(), job=None)

    def close(self) -> None:
        """Stop the workers (an idle one is asked to, a busy one killed); close an in-process state."""
        if self.in_process:
            if self._state is not None:
                _close(self._state)
            self._state = None
            return
        for w in self.workers:
            try:
                if w["proc"].is_alive() and w["job"] is None:
                    w["conn"].send(None)
            except (OSError, ValueError):
                pass
        for w in self.workers:
            if w["job"] is None:
                w["proc"].join(5)
            self._kill(w)
