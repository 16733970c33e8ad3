"""The planner inside PPO sampling (DISH iteration l >= 2): what it costs and how many particles
it needs, on the real humanoid with a trained policy and internal model.

    nice -n 19 .venv/bin/python benchmarks/planner_sampling.py [--policy PATH] [--model PATH]
        [--steps 300] [--seconds 40] [--particles 128] [--passes R] [--quality 1024,256,128,128x1]
        [--quality-steps 3000] [--out results.json]

Cost: two sampling workers in this one process (single-threaded numpy / torch, as in a worker
process), stepped round after round so both see the same machine load: iteration 1 (h = w^T t)
and iteration 2 (h planned at 1 Hz by the command planner with --particles particles). Reported:
samples/s of each, their ratio, the share of the iteration-2 worker's sampling time spent planning,
and where a plan's time goes (reference path, the model's inference of z_1, the particle filter).

Quality: an iteration-2 worker samples --quality-steps steps per env, recording every replanning's
inputs; each particle count of --quality replans all of them (seeds 0..2), so the counts are
compared on the same states; an entry NxR also sets the passes of the model's inference of z_1
(planner.infer_passes = R; the plain N keeps the config's). The plan-ref error is the RMS [m] between a plan's mean path and the
reference root path it was asked to follow (k = 1..K_plan), over all plans.

Defaults use the shipped reference artifacts (read-only): artifacts/reference/iter-1/imitate and
artifacts/reference/iter-1/fit-latent-dish.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
for _k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import torch  # noqa: E402

from dishctl.planning.commander import CommandPlannerSpec  # noqa: E402
from dishctl.planning.config import CommandPlannerConfig  # noqa: E402
from dishctl.rl.checkpoint import load_checkpoint, load_policy  # noqa: E402
from dishctl.rl.envs import EnvSpec  # noqa: E402
from dishctl.rl.sampler import RolloutWorker  # noqa: E402

REF = REPO / "artifacts" / "reference" / "iter-1"


def policy_params(path: Path, noise: float, rate: float) -> dict:
    pol = load_policy(path)
    s_mean, s_std = pol.s_norm.numpy_mean_std()
    return {"layers": pol.actor.numpy_layers(), "s_mean": s_mean, "s_std": s_std, "s_clip": pol.s_norm.clip,
            "a_mean": pol.a_norm.mean.numpy().copy(), "a_std": pol.a_norm.std.numpy().copy(),
            "noise": noise, "rate": rate}


def env_spec_of_checkpoint(path: Path) -> EnvSpec:
    d = load_checkpoint(path)
    return EnvSpec("humanoid", json.loads(d["env"]["config"]))


def worker(spec: EnvSpec, weights, seed: int, envs: int, planner: CommandPlannerSpec | None) -> RolloutWorker:
    w = RolloutWorker(spec, envs, 0, seed, weights, list(range(len(weights))), commander=planner)
    w.reseed(0)
    return w


def plan_breakdown(w: RolloutWorker, n: int = 30) -> dict:
    """Where a replanning's time goes: the reference path (measured during sampling, cached as in
    sampling), the model's inference of z_1 (timed alone on env 0's history) and the filter (the rest)."""
    c = w.commander
    st = c.state[0]
    T = min(c.cfg.history_steps, len(st.feats))
    x_hist = torch.as_tensor(np.stack(st.feats[-T:]))
    h_hist = np.zeros((T, 1), np.float32)
    t0 = time.perf_counter()
    for _ in range(n):
        c.planner._initial_particles(x_hist, h_hist)
    inf = (time.perf_counter() - t0) / n
    tot = c.totals
    plan, ref = tot["plan_s"] / max(tot["plans"], 1), tot["reference_s"] / max(tot["plans"], 1)
    return {"reference_path_ms": 1e3 * ref, "inference_ms": 1e3 * inf, "filter_ms": 1e3 * (plan - ref - inf),
            "plan_ms": 1e3 * plan}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", type=Path, default=REF / "imitate" / "latest.pt")
    ap.add_argument("--model", type=Path, default=REF / "fit-latent-dish" / "model.pt")
    ap.add_argument("--envs", type=int, default=2, help="envs per worker (the paper profile's envs_per_worker)")
    ap.add_argument("--steps", type=int, default=300, help="steps per env per sample call")
    ap.add_argument("--seconds", type=float, default=40.0, help="total timing of the cost part")
    ap.add_argument("--particles", type=int, default=None, help="particles of the cost part (default: the config's)")
    ap.add_argument("--passes", type=int, default=None, help="planner.infer_passes of the cost part (default: the config's)")
    ap.add_argument("--quality", default="1024,256,128",
                    help="particle counts of the quality part, N or NxR (R = inference passes); '' to skip")
    ap.add_argument("--quality-steps", type=int, default=3000, help="steps per env per particle count")
    ap.add_argument("--history", type=int, default=None, help="command_planner.history_steps (default: the config's)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    spec = env_spec_of_checkpoint(args.policy)
    weights = load_checkpoint(args.policy)["command_weights"]
    params = policy_params(args.policy, noise=0.02, rate=1.0)
    base_cfg = CommandPlannerConfig()
    if args.history:
        base_cfg = base_cfg.model_copy(update={"history_steps": args.history})
    n_cost = args.particles or base_cfg.planner.n_particles

    if args.passes:
        base_cfg = base_cfg.model_copy(update={"planner": base_cfg.planner.model_copy(update={"infer_passes": args.passes})})

    def planner_spec(n: int) -> CommandPlannerSpec:
        cfg = base_cfg.model_copy(update={"planner": base_cfg.planner.model_copy(update={"n_particles": n})})
        return CommandPlannerSpec.from_file(args.model, cfg, source=str(args.model))

    out: dict = {"policy": str(args.policy), "model": str(args.model), "envs_per_worker": args.envs,
                 "command_planner": base_cfg.model_dump(mode="json"), "load_before": os.getloadavg()}

    # ---- cost: iteration 1 vs iteration 2, interleaved
    if args.seconds <= 0:
        return _quality(args, out, spec, weights, params, planner_spec)
    w1 = worker(spec, weights, 1, args.envs, None)
    w2 = worker(spec, weights, 1, args.envs, planner_spec(n_cost))
    w1.sample(params, 10), w2.sample(params, 10)  # warm-up
    # CPU time of this (single-threaded) process: on a loaded machine wall time mostly measures the
    # other processes; the ratio of CPU times is what the planner adds to a worker's core
    t1 = t2 = 0.0
    n1 = n2 = plans = 0
    c_plan0 = w2.commander.totals["plan_cpu_s"]
    t_end = time.perf_counter() + args.seconds
    while time.perf_counter() < t_end or n1 == 0:
        a = time.process_time()
        s1 = w1.sample(params, args.steps)
        b = time.process_time()
        s2 = w2.sample(params, args.steps)
        c = time.process_time()
        t1, t2 = t1 + b - a, t2 + c - b
        n1, n2 = n1 + s1.r.size, n2 + s2.r.size
        plans += s2.n_plans
    p2 = w2.commander.totals["plan_cpu_s"] - c_plan0
    cost = {"particles": n_cost, "iter1_samples_per_cpu_s": n1 / t1, "iter2_samples_per_cpu_s": n2 / t2,
            "sampling_time_ratio_iter2_over_iter1": (t2 / n2) / (t1 / n1), "plan_share_of_iter2_sampling": p2 / t2,
            "plans": plans, "plans_per_1000_samples": 1000.0 * plans / n2, "cpu_ms_per_plan": 1e3 * p2 / max(plans, 1),
            "breakdown": plan_breakdown(w2)}
    w1.close(), w2.close()
    out["cost"] = cost
    print(f"cost ({n_cost} particles, {args.envs} envs, load {os.getloadavg()[0]:.2f}): iteration 1 "
          f"{cost['iter1_samples_per_cpu_s']:.0f} samples per CPU-s, iteration 2 {cost['iter2_samples_per_cpu_s']:.0f} "
          f"-> sampling time x{cost['sampling_time_ratio_iter2_over_iter1']:.3f}; planning "
          f"{100 * cost['plan_share_of_iter2_sampling']:.1f}% of iteration-2 sampling, {cost['cpu_ms_per_plan']:.1f} CPU-ms/plan, "
          f"{cost['plans_per_1000_samples']:.1f} plans per 1000 samples")
    bd = cost["breakdown"]
    print(f"  one plan (wall ms): reference path {bd['reference_path_ms']:.2f} ms, inference of z_1 {bd['inference_ms']:.2f} ms, "
          f"particle filter {bd['filter_ms']:.2f} ms")

    return _quality(args, out, spec, weights, params, planner_spec)


def _quality(args, out, spec, weights, params, planner_spec):
    """Plan-ref error per particle count on the same planning problems.

    One iteration-2 worker samples --quality-steps steps per env and records every replanning's
    inputs (feature history, commands, pose, reference path, warm start); then each particle count
    replans all of them from the same seeds, so the counts are compared on identical states (not
    on the different episodes their own commands would have produced)."""
    from dishctl.planning.planner import ParticlePlanner

    rows = [v.strip().lower().split("x") for v in args.quality.split(",") if v.strip()]
    counts = [(int(r[0]), int(r[1]) if len(r) > 1 else None) for r in rows]
    if not counts:
        if args.out:
            args.out.write_text(json.dumps(out, indent=2))
        return out
    w = worker(spec, weights, 7, args.envs, planner_spec(max(n for n, _ in counts)))
    problems = []
    orig = w.commander.planner.plan

    def recording(x_hist, pose, reward, nominal=None, hold_steps=None, h_hist=None):
        problems.append((np.array(x_hist), np.array(pose), reward, None if nominal is None else np.array(nominal),
                         hold_steps, None if h_hist is None else np.array(h_hist)))
        return orig(x_hist, pose, reward, nominal, hold_steps, h_hist)

    w.commander.planner.plan = recording
    segs = [w.sample(params, 300) for _ in range(max(1, args.quality_steps // 300))]
    eps = [e for s in segs for e in s.episodes]
    model, base = w.commander.model, w.commander.cfg.planner
    w.close()
    out["quality"] = {"problems": len(problems), "episodes": len(eps),
                      "fall_frac": float(np.mean([e["fell"] for e in eps])) if eps else float("nan"), "rows": []}
    print(f"quality: {len(problems)} planning problems from {len(eps)} episodes "
          f"({out['quality']['fall_frac']:.2f} fell), each replanned with every particle count, seeds 0..2")
    for n, passes in counts:
        sq, cnt, c0 = [], 0, time.process_time()
        upd = {"n_particles": n, **({"infer_passes": passes} if passes else {})}
        for seed in range(3):
            pl = ParticlePlanner(model, base.model_copy(update=upd), torch.Generator().manual_seed(seed))
            for x_hist, pose, reward, nominal, hold, h_hist in problems:
                plan = pl.plan(x_hist, pose, reward, nominal, hold, h_hist)
                K = plan.path.shape[0] - 1
                ref = reward.points(np.arange(1, K + 1) * reward.model_dt)
                d = plan.path[1:, :2] - ref
                sq.append(float(np.mean(np.sum(d * d, axis=1))))
                cnt += 1
        per = np.sqrt(np.asarray(sq))
        q = {"particles": n, "infer_passes": passes or base.infer_passes, "plan_ref_rms": float(np.sqrt(np.mean(sq))), "plan_ref_median": float(np.median(per)),
             "plan_ref_sem": float(np.std(per) / np.sqrt(len(per))), "plans": cnt,
             "cpu_ms_per_plan": 1e3 * (time.process_time() - c0) / max(cnt, 1)}
        out["quality"]["rows"].append(q)
        print(f"  {n:5d} particles, inference passes {passes or base.infer_passes or 'model R'}: plan-ref RMS {q['plan_ref_rms']:.4f} m (median per plan {q['plan_ref_median']:.4f}, "
              f"s.e. {q['plan_ref_sem']:.4f}) over {cnt} plans, {q['cpu_ms_per_plan']:.1f} CPU-ms/plan")
    out["load_after"] = os.getloadavg()
    if args.out:
        args.out.write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
