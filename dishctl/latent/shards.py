"""Data-parallel optimiser steps of an internal model on the CPU: one batch, `n` shards, one
gradient.

A fit splits each batch into `n` shards (`fit_latent.num_threads`), computes every shard's loss
and gradient at the same time on its own core with one torch intra-op thread, and sums the
shard gradients weighted by shard size: the gradient of the whole batch. Each shard draws its
random numbers from its own generator, seeded from the caller's, so the result does not depend on
timing, and the two ways of running the shards give the same numbers up to the order of the fp32
sums:

* `ProcessShardedStep` (`fit_latent.shard_workers: processes`, the default): shard 0 runs in this
  process, shards 1..n-1 in worker processes started once per fit. The model's parameters and
  buffers live in shared memory, so the optimiser's in-place update is what the workers compute
  with at the next step; a worker receives its shard as arrays and writes its gradient into a
  shared flat buffer. On this machine's two cores two processes ran a 64-window DISH step in 140 ms
  each, at the same time, where two threads of one process took 197 ms for 128 windows
  (benchmarks/latent_throughput.py): the APIAE's thousands of small ops per step serialise on the
  interpreter lock when two threads issue them.
* `ShardedStep` (`threads`): the shards in Python threads of this process (torch releases the GIL
  inside ops and autograd accumulates into .grad thread-safely); no processes to start.

A worker that dies or raises makes the step raise a `DataError` naming the shard; `close` (or
leaving the `with` block, or the fit's end) stops the workers, and a worker whose parent is gone
exits when its pipe closes.
"""

from __future__ import annotations

import math
import traceback
from typing import Any, Protocol

import numpy as np
import torch

from dishctl.errors import DataError
from dishctl.latent.base import InternalModel
from dishctl.latent.batch import Batch
from dishctl.latent.pathloss import PathStarts


class StepFn(Protocol):
    def __call__(self, model: InternalModel, batch: Any, gen: torch.Generator) -> tuple[float, dict[str, float]]: ...

    def close(self) -> None: ...


def mkldnn_matmul_flags() -> Any:
    """torch's oneDNN matmul settings (`fp32_precision`), or None on a build without them."""
    flags = getattr(getattr(torch.backends, "mkldnn", None), "matmul", None)
    return flags if flags is not None and hasattr(flags, "fp32_precision") else None


def _shard_bounds(B: int, n: int) -> np.ndarray:
    return np.linspace(0, B, n + 1).astype(int)


def _shard(batch: Any, bounds: np.ndarray, i: int) -> Any:
    """Shard i of a batch: windows bounds[i]:bounds[i+1] and, when the batch carries path-loss starts,
    the same share of them, with the path weight rescaled so that the shards' window-weighted sum of
    losses is the whole batch's loss (`_local` weights shard i by its share of the windows)."""
    B = int(bounds[-1])
    sl = slice(int(bounds[i]), int(bounds[i + 1]))
    path = getattr(batch, "path", None)
    if path is None:
        return type(batch)(batch.xn[sl], batch.h[sl], batch.a_n[sl])
    P, n = len(path), len(bounds) - 1
    pb = _shard_bounds(P, n)
    p_share, w_share = (int(pb[i + 1]) - int(pb[i])) / P, (sl.stop - sl.start) / B
    return type(batch)(batch.xn[sl], batch.h[sl], batch.a_n[sl], path.subset(slice(int(pb[i]), int(pb[i + 1]))),
                       batch.path_weight * p_share / w_share)


def _local(model: InternalModel, batch: Any, gen: torch.Generator, w: float) -> tuple[float, dict[str, float]]:
    loss, stats = model.loss(batch, gen)
    if torch.isfinite(loss):
        (loss * w if w != 1.0 else loss).backward()
    return loss.item(), stats


class ShardedStep:
    """Loss and gradient of a batch, split into `n` shards computed by `n` Python threads
    (see the module docstring); n = 1 is the plain step."""

    def __init__(self, n: int, flush_denormal: bool = False):
        self.n = max(1, int(n))
        self.flush_denormal = bool(flush_denormal)
        self.pool = None
        if self.n > 1:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(self.n, thread_name_prefix="fit-shard")

    def __call__(self, model: InternalModel, batch: Any, gen: torch.Generator) -> tuple[float, dict[str, float]]:
        B = batch.xn.shape[0]
        n = min(self.n, B)
        if n == 1 or self.pool is None:
            loss, stats = _local(model, batch, gen, 1.0)
            return (loss if math.isfinite(loss) else math.nan), stats
        seeds = torch.randint(0, 2**62, (n,), generator=gen).tolist()
        bounds = _shard_bounds(B, n)

        def work(i: int) -> tuple[float, dict[str, float], float]:
            torch.set_flush_denormal(self.flush_denormal)  # per thread (MXCSR); see `fit`
            w = (int(bounds[i + 1]) - int(bounds[i])) / B
            loss, stats = _local(model, _shard(batch, bounds, i), torch.Generator().manual_seed(int(seeds[i])), w)
            return loss, stats, w

        return _combine(list(self.pool.map(work, range(n))))

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()
            self.pool = None


def _combine(out: list[tuple[float, dict[str, float], float]]) -> tuple[float, dict[str, float]]:
    total = sum(l * w for l, _, w in out)
    keys = list(dict.fromkeys(k for _, st, _ in out for k in st))
    # a statistic some shards lack (a shard with no path-loss starts) is the mean of those that have it
    stats = {k: sum(st[k] * w for _, st, w in out if k in st) / sum(w for _, st, w in out if k in st) for k in keys}
    return total, stats


def _shard_worker(conn: Any, model: InternalModel, grad: torch.Tensor, flush_denormal: bool,
                  matmul_precision: str | None = None) -> None:
    """A worker process: per message (xn, h, a_n, path-loss starts' arrays or None, path weight, seed,
    w), the loss of that shard and its gradient
    times w written into `grad` (flat, shared); replies (loss, stats, which parameters have a
    gradient) or ('error', text). It computes with the parent's matmul precision."""
    torch.set_num_threads(1)
    torch.set_flush_denormal(flush_denormal)
    flags = mkldnn_matmul_flags()
    if matmul_precision is not None and flags is not None:
        flags.fp32_precision = matmul_precision
    params = list(model.parameters())
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if msg is None:
            return
        try:
            xn, h, a_n, path, path_weight, seed, w = msg
            for p in params:
                p.grad = None
            batch = Batch(torch.from_numpy(xn), torch.from_numpy(h), torch.from_numpy(a_n),
                          PathStarts.from_arrays(path) if path is not None else None, float(path_weight))
            loss, stats = _local(model, batch, torch.Generator().manual_seed(int(seed)), float(w))
            off, has = 0, []
            for p in params:
                k = p.numel()
                has.append(p.grad is not None)
                if p.grad is not None:
                    grad[off:off + k].copy_(p.grad.reshape(-1))
                off += k
            conn.send((loss, stats, has))
        except Exception:  # reported to the parent, which raises
            conn.send(("error", traceback.format_exc(limit=4)))


class ProcessShardedStep:
    """Loss and gradient of a batch, split into `n` shards: shard 0 here, the others in n-1 worker
    processes sharing the model's memory (see the module docstring)."""

    def __init__(self, n: int, model: InternalModel, flush_denormal: bool = False):
        import torch.multiprocessing as mp

        self.n = max(1, int(n))
        self.flush_denormal = bool(flush_denormal)
        self.model = model
        self.conns: list[Any] = []
        self.procs: list[Any] = []
        self.grads: list[torch.Tensor] = []
        self.broken: str | None = None  # why an earlier step failed (the workers are then stopped)
        if self.n == 1:
            return
        model.share_memory()  # in place: the optimiser keeps its parameters, the workers see its updates
        size = sum(p.numel() for p in model.parameters())
        ctx = mp.get_context("spawn")  # no fork of a process whose OpenMP pool may be running
        precision = getattr(mkldnn_matmul_flags(), "fp32_precision", None)  # fit_latent.matmul_precision here
        try:
            for i in range(1, self.n):
                grad = torch.zeros(size).share_memory_()
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_shard_worker, name=f"fit-shard-{i}", daemon=True,
                                   args=(child, model, grad, self.flush_denormal, precision))
                proc.start()
                child.close()
                self.conns.append(parent)
                self.procs.append(proc)
                self.grads.append(grad)
        except Exception:
            self.close()
            raise

    def __call__(self, model: InternalModel, batch: Any, gen: torch.Generator) -> tuple[float, dict[str, float]]:
        if model is not self.model:
            raise ValueError("ProcessShardedStep: called with another model than the one its workers share")
        if self.broken:
            raise DataError(f"fit shards: an earlier step failed ({self.broken}); the workers are stopped")
        try:
            return self._step(model, batch, gen)
        except BaseException as e:
            # replies of the other workers may still be in flight: stop them all, so no later step
            # reads an old reply or races a worker still writing its gradient
            self.broken = type(e).__name__
            self.close()
            raise

    def _step(self, model: InternalModel, batch: Any, gen: torch.Generator) -> tuple[float, dict[str, float]]:
        B = batch.xn.shape[0]
        n = min(self.n, B)
        if n == 1:
            loss, stats = _local(model, batch, gen, 1.0)
            return (loss if math.isfinite(loss) else math.nan), stats
        seeds = torch.randint(0, 2**62, (n,), generator=gen).tolist()
        bounds = _shard_bounds(B, n)
        ws = [(int(bounds[i + 1]) - int(bounds[i])) / B for i in range(n)]
        for i in range(1, n):
            sh = _shard(batch, bounds, i)
            path = getattr(sh, "path", None)
            self._send(i - 1, (sh.xn.numpy(), sh.h.numpy(), sh.a_n.numpy(), path.arrays() if path is not None else None,
                               getattr(sh, "path_weight", 0.0), seeds[i], ws[i]))
        torch.set_flush_denormal(self.flush_denormal)
        out = [(*_local(model, _shard(batch, bounds, 0), torch.Generator().manual_seed(int(seeds[0])), ws[0]), ws[0])]
        params = list(model.parameters())
        for i in range(1, n):
            loss, stats, has = self._recv(i - 1)
            out.append((loss, stats, ws[i]))
            if math.isfinite(loss):
                off = 0
                for p, got in zip(params, has):
                    k = p.numel()
                    if got:  # a parameter no shard reached keeps grad None, as with threads
                        g = self.grads[i - 1][off:off + k].view_as(p)
                        if p.grad is None:
                            p.grad = g.clone()
                        else:
                            p.grad.add_(g)
                    off += k
        return _combine(out)

    def _send(self, j: int, msg: Any) -> None:
        try:
            self.conns[j].send(msg)
        except (BrokenPipeError, EOFError, OSError) as e:
            raise DataError(f"fit shard {j + 1}: its worker process is gone ({type(e).__name__}; exit code "
                            f"{self.procs[j].exitcode})") from None

    def _recv(self, j: int) -> tuple[float, dict[str, float], list[bool]]:
        try:
            reply = self.conns[j].recv()
        except (EOFError, OSError):
            self.procs[j].join(1.0)
            raise DataError(f"fit shard {j + 1}: its worker process died (exit code {self.procs[j].exitcode})") from None
        if isinstance(reply, tuple) and len(reply) == 2 and reply[0] == "error":
            raise DataError(f"fit shard {j + 1} failed in its worker process:\n{reply[1]}")
        return reply

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(None)
            except (BrokenPipeError, EOFError, OSError):
                pass
        for p in self.procs:
            p.join(5.0)
            if p.is_alive():
                p.terminate()
                p.join(1.0)
        for c in self.conns:
            c.close()
        self.conns, self.procs, self.grads = [], [], []

    def __enter__(self) -> "ProcessShardedStep":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def make_step(n: int, model: InternalModel, workers: str = "processes", flush_denormal: bool = False) -> StepFn:
    """The fit's step over n shards: processes (default) or threads (also inside a daemonic process)."""
    import multiprocessing

    # a daemonic process (e.g. a pool worker) may not start children: its shards run in threads
    if workers == "threads" or int(n) <= 1 or multiprocessing.current_process().daemon:
        return ShardedStep(n, flush_denormal)
    if workers != "processes":
        raise ValueError(f"shard workers must be 'processes' or 'threads', got {workers!r}")
    return ProcessShardedStep(n, model, flush_denormal)
