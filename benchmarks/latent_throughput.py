"""APIAE training throughput: windows per second of one optimiser step (K=10, n_x=90, L=32, R=4 by default, --R).

Each configuration runs in a fresh subprocess (thread settings such as OMP_WAIT_POLICY only take
effect before torch loads), rounds are interleaved so load from other processes hits every
configuration alike, and the best round counts. The named baseline is `naive`: a straightforward
torch port of the authors' TF-1 graph (a dense layer onto the entries of A/b/sigma + batched
matmuls, the Gaussian log-density composed from autograd ops, particle histories concatenated and
gathered at every resampling), with torch's intra-op threads. Ratios are against it, in the same run.

    .venv/bin/python benchmarks/latent_throughput.py                 # table + breakdown
    .venv/bin/python benchmarks/latent_throughput.py --rounds 5 --batch 128 --threads 2
    .venv/bin/python benchmarks/latent_throughput.py --inprocess --reps 4   # one process: robust under heavy load
    .venv/bin/python benchmarks/latent_throughput.py --model .../fit-latent-dish/model.pt \
        --rollouts .../collect-rollouts/rollouts.h5      # a fitted model on real windows

How many rows the row-sparse backward drops depends on how peaked the particle weights are: few on
standard-normal windows with a fresh model (~30%), most on real windows with a fitted model (~86%
on the reference rollouts), so both settings are worth timing. `x best naive` divides by the
fastest naive row of the run (1 or t threads), the fairer baseline when load makes intra-op threads
stall.

Rows: `dish` is what `fit` runs (fused kernels, full gradient through the adaptations, the
row-sparse backward of the generative net, the batch split into one shard per core, each shard in
its own process with one intra-op thread: `fit_latent.shard_workers: processes`); `dish-threads` the
same shards in threads of one process (`shard_workers: threads`, the previous code path); `dish-dense` the same with the dense backward (`grad_row_tol = 0`, the previous code
path); `dish-envelope` runs the adaptations without a graph; `-bf16` lets oneDNN compute the fp32 matmuls in bf16 (fit-latent's
`matmul_precision: bf16`); `intraop` rows use torch's OpenMP threads instead of shards, with libgomp's
default (`passive`) or spinning (`active`, OMP_WAIT_POLICY=ACTIVE) wait policy. The breakdown splits
one single-thread step into its parts (CPU time of the thread, so other load barely shifts it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- the baseline
def naive_step_factory(B: int, K: int, n_x: int, L: int, R: int, seed: int, x=None):
    """The authors' APIAE graph ('af' mode) written straightforwardly in torch (on windows `x`
    (B, K, n_x), normalised, or standard-normal ones)."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    n_z, n_u, dt, ur = 3, 1, 0.1, 0.1

    class Naive(nn.Module):
        def __init__(self):
            super().__init__()
            self.dyn1 = nn.Linear(n_z, 16)
            self.dyn2 = nn.Linear(16, n_z * n_z + n_z + n_z * n_u, bias=False)
            self.gen1 = nn.Linear(n_z, 128)
            self.gen2 = nn.Linear(128, 2 * n_x)
            self.rnn = nn.RNN(n_x, 8, batch_first=True)
            self.mu_l, self.ls_l, self.u_l = nn.Linear(8, n_z), nn.Linear(8, n_z), nn.Linear(16, n_u)

        def lnorm(self, x, mu, var):
            return (-0.5 * (x - mu) ** 2 / var - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True) \
                - 0.5 * torch.log(var).sum(-1, keepdim=True)

        def propagate(self, z, u):
            out = self.dyn2(torch.softmax(self.dyn1(z), -1))
            A = out[..., : n_z * n_z].reshape(*z.shape[:-1], n_z, n_z)
            b = out[..., n_z * n_z: n_z * n_z + n_z].unsqueeze(-1)
            s = out[..., n_z * n_z + n_z:].reshape(*z.shape[:-1], n_z, n_u)
            return z + ((A @ z.unsqueeze(-1) + b + s @ u.unsqueeze(-1)).squeeze(-1)) * dt

        def state_cost(self, x, z):
            o = self.gen2(torch.tanh(self.gen1(z)))
            mu, lv = o.chunk(2, -1)
            return -self.lnorm(x, mu, torch.exp(lv))

        def forward(self, x):
            hs, hN = self.rnn(torch.flip(x, [1]))
            hs = torch.flip(hs, [1])
            muhat = self.mu_l(hN[0])[:, None, None]  # (B,1,1,n_z)
            sighat = torch.exp(self.ls_l(hN[0]))[:, None, None] + 1e-9
            uff = self.u_l(torch.cat([hs[:, 1:], hs[:, :-1]], -1))[:, None]  # (B,1,K-1,n_u)
            xs = x[:, None]  # (B,1,K,n_x)
            for _ in range(R):
                z0 = muhat + sighat.sqrt() * torch.randn(B, L, 1, n_z)
                dw = torch.randn(B, L, K - 1, n_u) * math.sqrt(dt)
                zseq, dwseq = z0, torch.zeros(B, L, 1, n_u)
                S = (self.lnorm(z0, muhat, sighat) - self.lnorm(z0, torch.zeros(1), torch.full((1,), 10.0))
                     + self.state_cost(xs[:, :, :1], z0)).squeeze(-1).squeeze(-1)
                logw = -S - math.log(L)
                lse = torch.logsumexp(logw, 1, keepdim=True)
                logw = logw - lse
                bound = lse
                for k in range(K - 1):
                    dwk, uk = dw[:, :, k:k + 1], uff[:, :, k:k + 1]
                    zk = self.propagate(zseq[:, :, k:k + 1], uk + dwk / dt)
                    zseq = torch.cat([zseq, zk], 2)
                    dwseq = torch.cat([dwseq, dwk], 2)
                    sc = 0.5 * (uk ** 2).sum(-1, keepdim=True) * dt + (uk * dwk).sum(-1, keepdim=True)
                    Sk = (self.state_cost(xs[:, :, k + 1:k + 2], zk) + sc).squeeze(-1).squeeze(-1)
                    logw = logw - Sk
                    lse = torch.logsumexp(logw, 1, keepdim=True)
                    logw = logw - lse
                    bound = bound + lse
                    ess = 1 / torch.exp(2 * logw).sum(1, keepdim=True)
                    need = (ess < 0.3 * L)
                    idx = torch.where(need, torch.multinomial(logw.exp(), L, True), torch.arange(L)[None])
                    zseq = torch.gather(zseq, 1, idx[:, :, None, None].expand_as(zseq))
                    dwseq = torch.gather(dwseq, 1, idx[:, :, None, None].expand_as(dwseq))
                    logw = torch.where(need, torch.full_like(logw, -math.log(L)), logw)
                alpha = logw.exp()[..., None, None]
                muhat = (1 - ur) * muhat + ur * (alpha * zseq[:, :, :1]).sum(1, keepdim=True)
                uff = uff + ur * (alpha * dwseq[:, :, 1:]).sum(1, keepdim=True) / dt
            return bound.sum() / B

    model = Naive()
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    x = torch.randn(B, K, n_x) if x is None else x

    def step():
        loss = -model(x)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def dish_step_factory(B: int, K: int, n_x: int, L: int, R: int, seed: int, adapt_grad: str, shards: int = 1,
                      row_tol: float | None = None, data=None, workers: str = "processes"):
    """One optimiser step as `dishctl.latent.train.fit` takes it (`make_step`: `shards` shards in
    worker processes, or in threads with workers='threads').
    `data` = (model, xn, h): a fitted model and real normalised windows instead of a fresh model
    on standard-normal windows; `row_tol` overrides the row-sparse backward's tolerance."""
    import torch

    from dishctl.latent.apiae import DishModel
    from dishctl.latent.config import APIAEConfig
    from dishctl.latent.io import ModelMeta
    from dishctl.latent.shards import make_step
    from dishctl.latent.train import Batch

    g = torch.Generator().manual_seed(seed)
    if data is None:
        model = DishModel(APIAEConfig(K=K, L=L, R=R, adapt_grad=adapt_grad), ModelMeta("bench", n_x), seed=seed)
        xn, h = torch.randn(B, K, n_x, generator=g), torch.randn(B, K - 1, 1, generator=g)
    else:
        model, xn, h = data
        model.cfg.adapt_grad = adapt_grad
    if row_tol is not None:
        model.cfg.grad_row_tol = row_tol
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    batch = Batch(xn, h, torch.zeros(B, K - 1, 1))
    sharded = make_step(shards, model, workers, flush_denormal=True)

    def step():
        torch.set_flush_denormal(True)  # as `fit` does (per thread; off again for the naive rows)
        opt.zero_grad()
        sharded(model, batch, g)
        opt.step()
        torch.set_flush_denormal(False)

    return step, model, xn, h, g, opt


def real_data(args: argparse.Namespace):
    """(model, xn (B, K, n_x), h (B, K-1, 1)) from --model / --rollouts, or None."""
    if not args.model:
        return None
    from dishctl.latent.io import load_model
    from dishctl.latent.rollouts import read_windows
    from dishctl.latent.train import WindowTensors

    model = load_model(args.model, expect_kind="dish")
    ws = read_windows(args.rollouts, K=model.cfg.K)
    idx = np.random.default_rng(0).permutation(len(ws))[: args.batch]
    b = WindowTensors(ws.subset(np.sort(idx)), model).batch(slice(None))
    return model, b.xn, b.h


def worker(args: argparse.Namespace) -> None:
    import torch

    if args.bf16:
        torch.backends.mkldnn.matmul.fp32_precision = "bf16"
    shards = args.threads if args.par == "shards" else 1
    torch.set_num_threads(1 if args.par == "shards" else args.threads)
    B, K, n_x, L, R = args.batch, 10, 90, 32, args.R
    data = real_data(args)
    if data is not None:
        B = data[1].shape[0]
        n_x = data[1].shape[2]
    if args.impl == "naive":
        step = naive_step_factory(B, K, n_x, L, R, 0, x=None if data is None else data[1])
    else:
        step = dish_step_factory(B, K, n_x, L, R, 0, "envelope" if args.impl == "dish-envelope" else "full",
                                 shards, row_tol=0.0 if args.impl == "dish-dense" else None, data=data,
                                 workers="threads" if args.impl == "dish-threads" else "processes")[0]
    step()
    step()  # warm-up
    best = math.inf
    for _ in range(args.reps):
        t0 = time.perf_counter()
        step()
        best = min(best, time.perf_counter() - t0)
    print(json.dumps({"windows_per_s": B / best, "step_ms": best * 1e3}))


def breakdown(args: argparse.Namespace) -> None:
    """Where the time of one dish step goes (single thread, CPU time of this thread)."""
    import torch

    torch.set_num_threads(1)
    B, K, n_x, L, R = args.batch, 10, 90, 32, args.R
    data = real_data(args)
    if data is not None:
        B, n_x = data[1].shape[0], data[1].shape[2]
    step, model, xn, h, g, opt = dish_step_factory(B, K, n_x, L, R, 0, "full", data=data)

    def tmin(f, n=5):
        f()
        best = math.inf
        for _ in range(n):
            t0 = time.thread_time()
            f()
            best = min(best, time.thread_time() - t0)
        return best * 1e3

    def fwd_graph():
        return -model.elbo_normalised(xn, h, g).elbo.mean()

    def fwd_nograd():
        with torch.no_grad():
            model.elbo_normalised(xn, h, g)

    t_step = tmin(step)
    t_fwd = tmin(fwd_graph)
    t_fwd_ng = tmin(fwd_nograd)

    def bwd():
        loss = fwd_graph()
        opt.zero_grad()
        loss.backward()

    t_fb = tmin(bwd)
    # Per-step kernels at the batch's particle count N = B L, times R K calls per optimiser step.
    z = torch.randn(B, L, 3, requires_grad=True)
    x1 = xn[:, 0]
    gen, dyn = model.gen, model.dyn
    n_calls = R * K

    def nll_fb():
        gen.nll(z, x1).sum().backward()

    def nll_f():
        with torch.no_grad():
            gen.nll(z, x1)

    v = torch.randn(B, L, 1)

    def dyn_fb():
        dyn.euler(z, v, 0.1).sum().backward()

    t_nll_fb, t_nll_f, t_dyn_fb = tmin(nll_fb, 10), tmin(nll_f, 10), tmin(dyn_fb, 10)
    t_opt = tmin(lambda: opt.step(), 10)
    N = B * L
    flops_gen = n_calls * N * (2 * 3 * 128 + 2 * 128 * 2 * n_x) * 3  # forward + 2x backward matmuls
    rows = {
        "one optimiser step (1 thread)": t_step,
        "  forward with graph": t_fwd,
        "  forward without graph": t_fwd_ng,
        "  forward + backward": t_fb,
        "  optimiser (Adam)": t_opt,
        f"  generative net + likelihood, fwd+bwd ({n_calls} calls)": t_nll_fb * n_calls,
        "    of which forward": t_nll_f * n_calls,
        f"  locally linear dynamics, fwd+bwd ({(K - 1) * R} calls)": t_dyn_fb * (K - 1) * R,
    }
    rest = t_fb - t_nll_fb * n_calls - t_dyn_fb * (K - 1) * R
    rows["  particle filter bookkeeping, RNN, autograd engine (rest)"] = rest
    print(json.dumps({"rows": rows, "gen_gflop": flops_gen / 1e9, "batch": B}))


def inprocess(args: argparse.Namespace) -> None:
    """Naive, dish, dish-dense and dish-envelope steps built in ONE process on one thread and timed
    interleaved, step by step: under heavy load (when a subprocess per row takes minutes and
    intra-op threads stall) this is the robust comparison. Reports the best thread CPU time and the
    best wall time of each."""
    import torch

    torch.set_num_threads(1)
    B, K, n_x, L, R = args.batch, 10, 90, 32, args.R
    steps = {}
    for impl in ("naive", "dish", "dish-dense", "dish-envelope"):
        data = real_data(args)  # a fresh copy of the fitted model per row
        if data is not None:
            B, n_x = data[1].shape[0], data[1].shape[2]
        if impl == "naive":
            steps[impl] = naive_step_factory(B, K, n_x, L, R, 0, x=None if data is None else data[1])
        else:
            steps[impl] = dish_step_factory(B, K, n_x, L, R, 0, "envelope" if impl == "dish-envelope" else "full", 1,
                                            row_tol=0.0 if impl == "dish-dense" else None, data=data)[0]
    for f in steps.values():
        f()
        f()
    cpu = {k: math.inf for k in steps}
    wall = {k: math.inf for k in steps}
    load0 = os.getloadavg()[0]
    for _ in range(args.reps):
        for k, f in steps.items():
            t0, c0 = time.perf_counter(), time.thread_time()
            f()
            cpu[k] = min(cpu[k], time.thread_time() - c0)
            wall[k] = min(wall[k], time.perf_counter() - t0)
    what = f"real windows of {args.rollouts}, weights of {args.model}" if args.model else \
        "standard-normal windows, freshly initialised dish model"
    print(f"in-process, 1 thread, interleaved, best of {args.reps} steps, batch {B}, on {what}; load average "
          f"{load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end")
    print(f"{'impl':15s} {'CPU ms':>8s} {'wall ms':>8s} {'windows/s':>10s} {'x naive (CPU)':>14s} {'x naive (wall)':>15s}")
    for k in steps:
        print(f"{k:15s} {cpu[k] * 1e3:8.1f} {wall[k] * 1e3:8.1f} {B / wall[k]:10.1f} {cpu['naive'] / cpu[k]:14.2f} "
              f"{wall['naive'] / wall[k]:15.2f}")


def run_sub(impl: str, threads: int, par: str, omp: str, batch: int, reps: int, data_args: list[str], R: int = 4) -> dict:
    bf16 = impl.endswith("-bf16")
    impl = impl.removesuffix("-bf16")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("OMP_WAIT_POLICY", None)
    if omp == "active":
        env["OMP_WAIT_POLICY"] = "ACTIVE"
    cmd = [sys.executable, __file__, "--worker", "--impl", impl, "--threads", str(threads), "--par", par,
           "--batch", str(batch), "--reps", str(reps), "--R", str(R)] + (["--bf16"] if bf16 else []) + data_args
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--breakdown-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--breakdown-only", action="store_true", help="only the per-component breakdown")
    ap.add_argument("--no-breakdown", action="store_true", help="only the table")
    ap.add_argument("--impl", default="dish")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--par", default="shards", help=argparse.SUPPRESS)
    ap.add_argument("--bf16", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--batch", type=int, default=128, help="windows per optimiser step")
    ap.add_argument("--R", type=int, default=4, help="path-integral passes (R-1 adaptations; the authors' DISH config: 1)")
    ap.add_argument("--reps", type=int, default=4, help="timed steps per round (best counts)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds per configuration")
    ap.add_argument("--inprocess", action="store_true", help="naive / dish / dish-dense / dish-envelope interleaved "
                    "in one process on one thread (robust under heavy load)")
    ap.add_argument("--rows", default=None, help="only these impls, e.g. naive,dish,dish-dense (keeps a run short)")
    ap.add_argument("--full", action="store_true", help="also the intra-op rows and the OMP wait policies")
    ap.add_argument("--model", default=None, help="a fitted dish model.pt: time it on real windows (with --rollouts)")
    ap.add_argument("--rollouts", default=None, help="rollouts.h5 whose windows the step runs on (with --model)")
    args = ap.parse_args()
    if bool(args.model) != bool(args.rollouts):
        ap.error("--model and --rollouts go together")
    if args.worker:
        worker(args)
        return
    if args.breakdown_worker:
        breakdown(args)
        return
    if args.inprocess:
        inprocess(args)
        return
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    data_args = ["--model", args.model, "--rollouts", args.rollouts] if args.model else []
    if not args.breakdown_only:
        t = args.threads
        # (impl, threads, parallelism, OMP wait policy); the first row is the named baseline.
        configs = [("naive", t, "intraop", "passive"), ("naive", 1, "intraop", "passive"),
                   ("dish", t, "shards", "passive"), ("dish-threads", t, "shards", "passive"),
                   ("dish", 1, "intraop", "passive"),
                   ("dish-dense", 1, "intraop", "passive"), ("dish-envelope", t, "shards", "passive"),
                   ("dish-bf16", t, "shards", "passive")]
        if args.full:
            configs += [("naive", t, "intraop", "active"), ("dish", t, "intraop", "passive"),
                        ("dish", t, "intraop", "active")]
        configs = list(dict.fromkeys(configs))  # --threads 1 makes some rows the same
        if args.rows:
            keep = set(args.rows.split(","))
            configs = [c for c in configs if c[0] in keep]
            if not configs or configs[0][0] != "naive":
                ap.error("--rows must include naive (the baseline)")
        best: dict[tuple, dict] = {}
        load0 = os.getloadavg()[0]
        for _ in range(args.rounds):
            for c in configs:
                r = run_sub(c[0], c[1], c[2], c[3], args.batch, args.reps, data_args, args.R)
                if c not in best or r["windows_per_s"] > best[c]["windows_per_s"]:
                    best[c] = r
        base = best[configs[0]]
        naive_best = max(r["windows_per_s"] for c, r in best.items() if c[0] == "naive")
        what = f"real windows of {args.rollouts}, weights of {args.model}" if args.model else \
            "standard-normal windows, freshly initialised dish model"
        print(f"APIAE training step, K=10 n_x=90 L=32 R={args.R}, batch {args.batch} windows, Adam step included "
              f"(best of {args.rounds} rounds x {args.reps} steps) on {what}; load average "
              f"{load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end")
        print(f"{'impl':15s} {'threads':>7s} {'parallel':>9s} {'omp':>8s} {'step ms':>9s} {'windows/s':>10s} "
              f"{'x naive':>8s} {'x best naive':>13s}")
        for c in configs:
            r = best[c]
            print(f"{c[0]:15s} {c[1]:7d} {c[2]:>9s} {c[3]:>8s} {r['step_ms']:9.1f} {r['windows_per_s']:10.1f} "
                  f"{r['windows_per_s'] / base['windows_per_s']:8.2f} {r['windows_per_s'] / naive_best:13.2f}")
    if args.no_breakdown:
        return
    out = subprocess.run([sys.executable, __file__, "--breakdown-worker", "--batch", str(args.batch), "--R", str(args.R)] + data_args,
                         env=env, capture_output=True, text=True, check=True)
    bd = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"\nbreakdown of one dish step (1 thread, CPU ms of the thread, batch {bd['batch']}; "
          f"generative-net matmuls = {bd['gen_gflop']:.1f} GFLOP per step, dense):")
    for k, v in bd["rows"].items():
        print(f"  {k:62s} {v:8.1f} ms")


if __name__ == "__main__":
    main()
