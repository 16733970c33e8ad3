"""Samples/s of the whole imitate training loop vs the bare environment rollout rate.

    PYTHONPATH=. .venv/bin/python benchmarks/ppo_throughput.py [--env humanoid|toy] [--batch 2048]
        [--iters 2] [--bare-steps 600] [--no-ray]

Baseline (measured in the same run, right before and after each loop): the bare rollout rate,
i.e. `env.step` with a fixed action (no policy, no sampler, no learner) in as many parallel
processes as the loop has workers.
Then the training loop (sample -> batch -> PPO update -> log; checkpointing off) for the local
backend with 1 and 2 workers and the Ray backend (local `ray.init()`) with 2 workers. Printed:
samples/s and the ratio to the bare rate with the same number of processes; the gap is the cost of
policy inference, transfer and the (synchronous) learner update.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import tempfile
import time

import numpy as np


def _bare(kind: str, steps: int, seed: int, q) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from dishctl.rl.config import ImitateConfig
    from dishctl.rl.envs import make_env
    from dishctl.rl.train import env_spec_of

    spec = env_spec_of(ImitateConfig(env_kind=kind))
    env = make_env(spec)
    env.reset(seed=seed, options={"task": 1, "h": np.zeros(1), "phase": None})
    if kind == "humanoid":
        from dishctl.sim import layout

        a = -np.asarray(layout.ACTION_OFFSET, dtype=np.float64)  # the normaliser's mean action: a standing-ish pose
    else:
        a = np.zeros(env.action_size)
    n = 0
    t0 = time.perf_counter()
    while n < steps:
        _, _, term, trunc, _ = env.step(a)
        n += 1
        if term or trunc:
            env.reset(seed=seed + n, options={"task": 1, "h": np.zeros(1), "phase": None})
    q.put(n / (time.perf_counter() - t0))
    env.close()


def bare_rate(kind: str, n_procs: int, steps: int) -> float:
    """Aggregate env steps/s of n_procs processes stepping at once (resets excluded from nothing)."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    ps = [ctx.Process(target=_bare, args=(kind, steps, i, q)) for i in range(n_procs)]
    for p in ps:
        p.start()
    rates = [q.get() for _ in ps]
    for p in ps:
        p.join()
    return float(sum(rates))


def loop_rate(kind: str, backend: str, n_workers: int, batch: int, iters: int) -> dict:
    import torch

    from dishctl.rl.config import ImitateConfig
    from dishctl.rl.train import read_log, train

    torch.set_num_threads(1)
    over = {"env_kind": kind, "total_samples": batch * iters, "checkpoint_every": 10_000, "seed": 0,
            "ppo": {"batch_size": batch, "minibatch_size": 256,
                    "exploration": {"noise_beg": 0.02, "noise_end": 0.02}},
            "sampler": {"backend": backend, "n_workers": n_workers, "envs_per_worker": 1}}
    cfg = ImitateConfig.model_validate(over)
    init = "deepmimic:humanoid3d_walk" if kind == "humanoid" else None
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = train(cfg, d, init=init)
        total = time.perf_counter() - t0
        rows = read_log(res.log)
    it = np.array([r["iter_s"] for r in rows])
    samp = np.array([r["sample_s"] for r in rows])
    upd = np.array([r["update_s"] for r in rows])
    n = np.array([r["samples"] for r in rows])
    per_iter = np.diff(np.concatenate([[0], n]))
    return {"samples_per_s": float(per_iter.sum() / it.sum()), "sample_frac": float(samp.sum() / it.sum()),
            "update_frac": float(upd.sum() / it.sum()), "startup_and_total_s": total}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", choices=["humanoid", "toy"], default="humanoid")
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--iters", type=int, default=2)
    ap.add_argument("--bare-steps", type=int, default=600)
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    print(f"cpu cores: {os.cpu_count()}, load average at start: {os.getloadavg()[0]:.2f}")
    # bare rates are measured right before and after each loop, so a shared machine's changing
    # load hits baseline and loop alike; the ratio uses their mean
    configs = [("local", 1), ("local", 2)] + ([] if args.no_ray else [("ray", 2)])
    results = {}
    for backend, n in configs:
        before = bare_rate(args.env, n, args.bare_steps)
        try:
            r = loop_rate(args.env, backend, n, args.batch, args.iters)
        except Exception as exc:  # noqa: BLE001  (report and go on: e.g. ray not installed)
            print(f"train loop {backend} x{n}: failed ({type(exc).__name__}: {exc})")
            continue
        if backend == "ray":
            import ray

            ray.shutdown()
        after = bare_rate(args.env, n, args.bare_steps)
        base = 0.5 * (before + after)
        r.update(bare_before=before, bare_after=after, ratio=r["samples_per_s"] / base)
        results[f"{backend}x{n}"] = r
        print(f"{backend:5s} x{n}: bare env {before:7.1f} / {after:7.1f} steps/s (before / after); "
              f"train loop {r['samples_per_s']:7.1f} samples/s = {r['ratio']:.2f} x bare; "
              f"time sampling {r['sample_frac']:.0%}, updating {r['update_frac']:.0%}")
    print(json.dumps({"env": args.env, "batch": args.batch, "loop": results}))


if __name__ == "__main__":
    main()
