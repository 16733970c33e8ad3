"""APIAE training throughput: windows per second of one optimiser step (K=10, n_x=90, L=32, R=4).

Each configuration runs in a fresh subprocess (thread settings such as OMP_WAIT_POLICY only take
effect before torch loads), rounds are interleaved so load from other processes hits every
configuration alike, and the best round counts. The named baseline is `naive`: a straightforward
torch port of the authors' TF-1 graph (a dense layer onto the entries of A/b/sigma + batched
matmuls, the Gaussian log-density composed from autograd ops, particle histories concatenated and
gathered at every resampling), with torch's intra-op threads. Ratios are against it, in the same run.

    .venv/bin/python benchmarks/latent_throughput.py                 # table + breakdown
    .venv/bin/python benchmarks/latent_throughput.py --rounds 5 --batch 128 --threads 2

Rows: `dish` is what `fit` runs (fused kernels, full gradient through the adaptations, the batch
split into one shard per thread, one intra-op thread each); `dish-envelope` runs the adaptations
without a graph; `-bf16` lets oneDNN compute the fp32 matmuls in bf16 (fit-latent's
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

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- the baseline
def naive_step_factory(B: int, K: int, n_x: int, L: int, R: int, seed: int):
    """The authors' APIAE graph ('af' mode) written straightforwardly in torch."""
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
            for r in range(R):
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
    x = torch.randn(B, K, n_x)

    def step():
        loss = -model(x)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def dish_step_factory(B: int, K: int, n_x: int, L: int, R: int, seed: int, adapt_grad: str, shards: int = 1):
    """One optimiser step as `dishctl.latent.train.fit` takes it (ShardedStep over `shards` threads)."""
    import torch

    from dishctl.latent.apiae import DishModel
    from dishctl.latent.config import APIAEConfig
    from dishctl.latent.io import ModelMeta
    from dishctl.latent.train import Batch, ShardedStep

    model = DishModel(APIAEConfig(K=K, L=L, R=R, adapt_grad=adapt_grad), ModelMeta("bench", n_x), seed=seed)
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    g = torch.Generator().manual_seed(seed)
    xn, h = torch.randn(B, K, n_x, generator=g), torch.randn(B, K - 1, 1, generator=g)
    batch = Batch(xn, h, torch.zeros(B, K - 1, 1))
    sharded = ShardedStep(shards)

    def step():
        opt.zero_grad()
        sharded(model, batch, g)
        opt.step()

    return step, model, xn, h, g, opt


def worker(args: argparse.Namespace) -> None:
    import torch

    if args.bf16:
        torch.backends.mkldnn.matmul.fp32_precision = "bf16"
    shards = args.threads if args.par == "shards" else 1
    torch.set_num_threads(1 if args.par == "shards" else args.threads)
    B, K, n_x, L, R = args.batch, 10, 90, 32, 4
    if args.impl == "naive":
        step = naive_step_factory(B, K, n_x, L, R, 0)
    else:
        step = dish_step_factory(B, K, n_x, L, R, 0, "envelope" if args.impl == "dish-envelope" else "full",
                                 shards)[0]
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
    B, K, n_x, L, R = args.batch, 10, 90, 32, 4
    step, model, xn, h, g, opt = dish_step_factory(B, K, n_x, L, R, 0, "full")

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
        f"    of which forward": t_nll_f * n_calls,
        f"  locally linear dynamics, fwd+bwd ({(K - 1) * R} calls)": t_dyn_fb * (K - 1) * R,
    }
    rest = t_fb - t_nll_fb * n_calls - t_dyn_fb * (K - 1) * R
    rows["  particle filter bookkeeping, RNN, autograd engine (rest)"] = rest
    print(json.dumps({"rows": rows, "gen_gflop": flops_gen / 1e9, "batch": B}))


def run_sub(impl: str, threads: int, par: str, omp: str, batch: int, reps: int) -> dict:
    bf16 = impl.endswith("-bf16")
    impl = impl.removesuffix("-bf16")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("OMP_WAIT_POLICY", None)
    if omp == "active":
        env["OMP_WAIT_POLICY"] = "ACTIVE"
    cmd = [sys.executable, __file__, "--worker", "--impl", impl, "--threads", str(threads), "--par", par,
           "--batch", str(batch), "--reps", str(reps)] + (["--bf16"] if bf16 else [])
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--breakdown-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--breakdown-only", action="store_true", help="only the per-component breakdown")
    ap.add_argument("--impl", default="dish")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--par", default="shards", help=argparse.SUPPRESS)
    ap.add_argument("--bf16", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--batch", type=int, default=128, help="windows per optimiser step")
    ap.add_argument("--reps", type=int, default=4, help="timed steps per round (best counts)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds per configuration")
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    if args.breakdown_worker:
        breakdown(args)
        return
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if not args.breakdown_only:
        t = args.threads
        # (impl, threads, parallelism, OMP wait policy); the first row is the named baseline.
        configs = [("naive", t, "intraop", "passive"), ("naive", t, "intraop", "active"), ("naive", 1, "intraop", "passive"),
                   ("dish", t, "shards", "passive"), ("dish-bf16", t, "shards", "passive"),
                   ("dish-envelope", t, "shards", "passive"),
                   ("dish", t, "intraop", "passive"), ("dish", t, "intraop", "active"), ("dish", 1, "intraop", "passive")]
        best: dict[tuple, dict] = {}
        for _ in range(args.rounds):
            for c in configs:
                r = run_sub(c[0], c[1], c[2], c[3], args.batch, args.reps)
                if c not in best or r["windows_per_s"] > best[c]["windows_per_s"]:
                    best[c] = r
        base = best[configs[0]]
        print(f"APIAE training step, K=10 n_x=90 L=32 R=4, batch {args.batch} windows, Adam step included "
              f"(best of {args.rounds} rounds x {args.reps} steps); load average now {os.getloadavg()[0]:.1f}")
        print(f"{'impl':15s} {'threads':>7s} {'parallel':>9s} {'omp':>8s} {'step ms':>9s} {'windows/s':>10s} {'x naive':>8s}")
        for c in configs:
            r = best[c]
            print(f"{c[0]:15s} {c[1]:7d} {c[2]:>9s} {c[3]:>8s} {r['step_ms']:9.1f} {r['windows_per_s']:10.1f} "
                  f"{r['windows_per_s'] / base['windows_per_s']:8.2f}")
    out = subprocess.run([sys.executable, __file__, "--breakdown-worker", "--batch", str(args.batch)],
                         env=env, capture_output=True, text=True, check=True)
    bd = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"\nbreakdown of one dish step (1 thread, CPU ms of the thread, batch {bd['batch']}; "
          f"generative-net matmuls = {bd['gen_gflop']:.1f} GFLOP per step):")
    for k, v in bd["rows"].items():
        print(f"  {k:62s} {v:8.1f} ms")


if __name__ == "__main__":
    main()
