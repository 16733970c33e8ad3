"""Samples/s of the whole imitate training loop vs the bare environment, and vs Stable-Baselines3.

    PYTHONPATH=. .venv/bin/python benchmarks/ppo_throughput.py [--env humanoid|toy] [--batch 4096]
        [--iters 2] [--bare-steps 600] [--envs-per-worker 1] [--no-ray] [--sb3] [--sb3-only]

Baselines (measured in the same run, right before and after each loop, in as many parallel
processes as the loop has workers; the ratio uses the mean of before and after):
- bare (fixed): `env.step` with one fixed action (the normaliser's mean action), no policy, no
  sampler, no learner. The humanoid falls within ~10 steps and is reset, which makes its physics
  cheaper than walking: this baseline is ~20% faster per step than the same env under a policy.
- bare (replay): `env.step` replaying, open loop after the same resets, the actions the loop's
  initial policy took in a closed-loop rehearsal (not timed): the same physics as the loop's,
  without the policy.
Then the training loop (sample -> batch -> PPO update -> log; checkpointing off) for the local
backend with 1 and 2 workers and the Ray backend (local `ray.init()`) with 2 workers. Printed:
samples/s, its ratio to each bare rate with the same number of processes, and `env share`: the
part of the loop's wall its workers spent inside `env.step` (the simulator's own share).

--sb3: also Stable-Baselines3's PPO (optional: `pip install stable-baselines3`) on the registered
`dish/HumanoidImitation-v0` with `MlpPolicy`, pi/vf 1024-512, `SubprocVecEnv` with 2 envs, n_steps
2048 (x2 envs = our batch), batch 256, 1 epoch, torch at 1 thread, and ours with the same batch,
minibatch, epochs and net, 2 local workers, both from a fresh policy (no warm start), run one
right after the other; printed: both samples/s (learn() wall, startup excluded) and the ratio.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import tempfile
import time

import numpy as np


def _policy_fn(kind: str):
    """The loop's initial policy as a numpy function s -> raw action (mean + DeepMimic exploration)."""
    import torch

    from dishctl.rl.config import ImitateConfig
    from dishctl.rl.envs import env_facts
    from dishctl.rl.ppo import PPOLearner
    from dishctl.rl.sampler import numpy_mlp_forward
    from dishctl.rl.train import apply_init, env_spec_of

    torch.set_num_threads(1)
    cfg = ImitateConfig(env_kind=kind)
    spec = env_spec_of(cfg)
    learner = PPOLearner(env_facts(spec), 1, len(cfg.command_weights), cfg.network, cfg.ppo, 0)
    if kind == "humanoid":
        apply_init(learner, "deepmimic:humanoid3d_walk", 1)
    p = learner.policy_params(0.02, 1.0)
    rng = np.random.default_rng(0)

    def act(s: np.ndarray) -> np.ndarray:
        x = np.concatenate([(np.asarray(s, np.float64) - p["s_mean"]) / p["s_std"], [0.0]])[None].astype(np.float32)
        mu = numpy_mlp_forward(p["layers"], x)[0]
        return (mu + 0.02 * rng.standard_normal(mu.shape)) * p["a_std"] + p["a_mean"]

    return act


def _bare(kind: str, steps: int, seed: int, actions: str, q) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from dishctl.rl.config import ImitateConfig
    from dishctl.rl.envs import make_env
    from dishctl.rl.train import env_spec_of

    spec = env_spec_of(ImitateConfig(env_kind=kind))
    opts = {"task": 1, "h": np.zeros(1), "phase": None}
    env = make_env(spec)
    if actions == "replay":  # rehearse closed loop with the policy, then time the same steps open loop
        pol = _policy_fn(kind)
        s, _ = env.reset(seed=seed, options=opts)
        plan = []
        for n in range(steps):
            a = pol(s)
            s, _, term, trunc, _ = env.step(a)
            plan.append(a)
            if term or trunc:
                s, _ = env.reset(seed=seed + n + 1, options=opts)
        env.close()
        env = make_env(spec)
    else:
        if kind == "humanoid":
            from dishctl.sim import layout

            a0 = -np.asarray(layout.ACTION_OFFSET, dtype=np.float64)  # the normaliser's mean action
        else:
            a0 = np.zeros(env.action_size)
        plan = [a0] * steps
    env.reset(seed=seed, options=opts)
    t0 = time.perf_counter()
    for n in range(steps):
        _, _, term, trunc, _ = env.step(plan[n])
        if term or trunc:
            env.reset(seed=seed + n + 1, options=opts)
    q.put(steps / (time.perf_counter() - t0))
    env.close()


def bare_rate(kind: str, n_procs: int, steps: int, actions: str = "fixed") -> float:
    """Aggregate env steps/s of n_procs processes stepping at once (resets included)."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    ps = [ctx.Process(target=_bare, args=(kind, steps, i, actions, q)) for i in range(n_procs)]
    for p in ps:
        p.start()
    rates = [q.get() for _ in ps]
    for p in ps:
        p.join()
    return float(sum(rates))


def _train_rows(over: dict, init: str | None) -> tuple[list[dict], float]:
    import torch

    from dishctl.rl.config import ImitateConfig
    from dishctl.rl.train import read_log, train

    torch.set_num_threads(1)
    cfg = ImitateConfig.model_validate(over)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = train(cfg, d, init=init)
        total = time.perf_counter() - t0
        return read_log(res.log), total


def loop_rate(kind: str, backend: str, n_workers: int, batch: int, iters: int, envs_per_worker: int = 1,
              warm_start: bool = True, exploration: dict | None = None) -> dict:
    over = {"env_kind": kind, "total_samples": batch * iters, "checkpoint_every": 10_000, "seed": 0,
            "ppo": {"batch_size": batch, "minibatch_size": 256, "epochs": 1,
                    "exploration": exploration or {"noise_beg": 0.02, "noise_end": 0.02}},
            "sampler": {"backend": backend, "n_workers": n_workers, "envs_per_worker": envs_per_worker}}
    init = "deepmimic:humanoid3d_walk" if kind == "humanoid" and warm_start else None
    rows, total = _train_rows(over, init)
    it = np.array([r["iter_s"] for r in rows])
    samp = np.array([r["sample_s"] for r in rows])
    upd = np.array([r["update_s"] for r in rows])
    env = np.array([r["env_step_s"] for r in rows])
    n = np.array([r["samples"] for r in rows])
    per_iter = np.diff(np.concatenate([[0], n]))
    return {"samples_per_s": float(per_iter.sum() / it.sum()), "sample_frac": float(samp.sum() / it.sum()),
            "update_frac": float(upd.sum() / it.sum()), "env_share": float(env.sum() / it.sum()),
            "startup_and_total_s": total}


def _sb3_env():
    import gymnasium as gym

    import dishctl.sim  # noqa: F401  (registers the env ids)

    return gym.make(dishctl.sim.ENV_ID)


def sb3_rate(batch: int, iters: int) -> float | None:
    """SB3 PPO samples/s on dish/HumanoidImitation-v0 (learn() wall), or None without SB3."""
    try:
        from stable_baselines3 import PPO
        from stable_baselines3.common.vec_env import SubprocVecEnv
    except ImportError:
        return None
    import torch

    torch.set_num_threads(1)
    n_envs = 2
    venv = SubprocVecEnv([_sb3_env] * n_envs, start_method="spawn")
    try:
        model = PPO("MlpPolicy", venv, n_steps=batch // n_envs, batch_size=256, n_epochs=1,
                    policy_kwargs={"net_arch": {"pi": [1024, 512], "vf": [1024, 512]}}, device="cpu", seed=0, verbose=0)
        t0 = time.perf_counter()
        model.learn(total_timesteps=batch * iters)
        wall = time.perf_counter() - t0
        return model.num_timesteps / wall
    finally:
        venv.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", choices=["humanoid", "toy"], default="humanoid")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--iters", type=int, default=2)
    ap.add_argument("--bare-steps", type=int, default=600)
    ap.add_argument("--envs-per-worker", type=int, default=1)
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--sb3", action="store_true", help="also Stable-Baselines3's PPO as a peer (humanoid)")
    ap.add_argument("--sb3-only", action="store_true", help="only the SB3 comparison")
    args = ap.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    print(f"cpu cores: {os.cpu_count()}, load average at start: {os.getloadavg()[0]:.2f}")
    configs = [] if args.sb3_only else [("local", 1), ("local", 2)] + ([] if args.no_ray else [("ray", 2)])
    results: dict[str, dict] = {}
    for backend, n in configs:
        load = os.getloadavg()[0]
        before = {k: bare_rate(args.env, n, args.bare_steps, k) for k in ("fixed", "replay")}
        try:
            r = loop_rate(args.env, backend, n, args.batch, args.iters, args.envs_per_worker)
        except Exception as exc:  # noqa: BLE001  (report and go on: e.g. ray not installed)
            print(f"train loop {backend} x{n}: failed ({type(exc).__name__}: {exc})")
            continue
        if backend == "ray":
            import ray

            ray.shutdown()
        after = {k: bare_rate(args.env, n, args.bare_steps, k) for k in ("fixed", "replay")}
        ratio = {k: r["samples_per_s"] / (0.5 * (before[k] + after[k])) for k in before}
        r.update(bare_before=before, bare_after=after, ratio_fixed=ratio["fixed"], ratio_replay=ratio["replay"],
                 load_avg=load)
        results[f"{backend}x{n}"] = r
        print(f"{backend:5s} x{n} (load {load:.2f}): bare fixed {before['fixed']:7.1f} / {after['fixed']:7.1f}, "
              f"replay {before['replay']:7.1f} / {after['replay']:7.1f} steps/s (before / after); "
              f"loop {r['samples_per_s']:7.1f} samples/s = {ratio['fixed']:.2f} x bare fixed, "
              f"{ratio['replay']:.2f} x bare replay; env share {r['env_share']:.0%}; "
              f"sampling {r['sample_frac']:.0%}, updating {r['update_frac']:.0%}")
    peer = None
    if (args.sb3 or args.sb3_only) and args.env == "humanoid":
        load = os.getloadavg()[0]
        sb3 = sb3_rate(args.batch, args.iters)
        if sb3 is None:
            print("sb3: skipped (stable-baselines3 not installed: pip install stable-baselines3)")
        else:
            ours = loop_rate(args.env, "local", 2, args.batch, args.iters, warm_start=False,
                             exploration={"noise_beg": 0.05, "noise_end": 0.05})["samples_per_s"]  # the defaults
            peer = {"sb3_samples_per_s": sb3, "ours_samples_per_s": ours, "ratio": ours / sb3, "load_avg": load}
            print(f"vs SB3 (load {load:.2f}): SB3 PPO {sb3:7.1f} samples/s, ours {ours:7.1f} samples/s = "
                  f"{ours / sb3:.2f} x SB3 (2 processes each, batch {args.batch}, minibatch 256, 1 epoch, 1024-512)")
    print(json.dumps({"env": args.env, "batch": args.batch, "envs_per_worker": args.envs_per_worker,
                      "loop": results, "sb3": peer}))


if __name__ == "__main__":
    main()
