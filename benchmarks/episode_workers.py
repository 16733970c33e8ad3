"""Evaluate and navigate episodes in N worker processes vs in one: wall time ratio, same metrics.

    PYTHONPATH=. .venv/bin/python benchmarks/episode_workers.py [--workers 2] [--episodes 2] [--nav-episodes 4]
        [--nav-seconds 6] [--episode-s S] [--planner N,K]

The smoke profile's evaluate (configs/smoke.yaml: 64 particles, horizon 10, 3 s episodes after a 1 s
lead-in, every task, `--episodes` per task) and navigation on the bug trap cut to `--nav-seconds`
(`--nav-episodes` episodes), with DeepMimic's walk policy and a randomly initialised DISH model, run
through `humanoid_following_workers` / `humanoid_navigation_workers` with workers = 1 (the baseline:
the stage's own process) and `--workers`, one after the other in the same run. Reported per row:
wall seconds of each (worker start-up included) and their ratio; the CPU seconds of each (this
process and its workers together: the pool's start-up overhead) and the ratio the wall would show
with a free core per worker, CPU(1) / (CPU(N) / N); the cores the run got, CPU(1) / wall(1); whether
the metrics agree to the digit (every field but the planner's timing); the 1-minute load average
before and after. On a shared machine the wall ratio moves with the others' load: Linux's autogroup
scheduling gives a session one share of the CPU however many processes it runs, so there the
N-worker wall shows the start-up cost and none of the gain.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TIMING = {"plan_seconds", "plan_ms_mean"}


def _untimed(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=2, help="evaluate episodes per task")
    ap.add_argument("--nav-episodes", type=int, default=4)
    ap.add_argument("--nav-seconds", type=float, default=6.0, help="time limit of the cut bug trap")
    ap.add_argument("--episode-s", type=float, default=None, help="evaluate episode length (default: the profile's, 3 s)")
    ap.add_argument("--planner", default=None, metavar="N,K",
                    help="particles and horizon of both planners (default: the profile's, 64,10)")
    args = ap.parse_args()

    import torch

    from dishctl.config import load_run_config
    from dishctl.latent.apiae import DishModel
    from dishctl.latent.config import APIAEConfig
    from dishctl.latent.io import ModelMeta
    from dishctl.planning.evaluate import humanoid_following_workers
    from dishctl.planning.maps import load_map
    from dishctl.planning.navigate import humanoid_navigation_workers
    from dishctl.planning.workers import HumanoidSetup
    from dishctl.sim.features import n_features, root_motion_index, root_motion_sign
    from stages._inputs import env_config

    torch.set_num_threads(1)
    cfg = load_run_config(ROOT / "configs" / "smoke.yaml")
    meta = ModelMeta("vel90", n_features("vel90"), root_motion_index("vel90").tolist(), root_motion_sign("vel90").tolist())
    model = DishModel(APIAEConfig(), meta, seed=0)
    model.x_mean[model.rm_index[0]] = 0.9  # walking forward
    spec = load_map("bugtrap").model_copy(update={"time_limit": args.nav_seconds})
    policy = "deepmimic:humanoid3d_walk"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "model.pt")
        model.save(path)
        ec = cfg.evaluate.model_copy(update={"episodes": args.episodes, "plots": False,
                                             "episode_s": args.episode_s or cfg.evaluate.episode_s})
        nc = cfg.navigate.model_copy(update={"episodes": args.nav_episodes})
        if args.planner:
            n, k = (int(v) for v in args.planner.split(","))
            ec = ec.model_copy(update={"planner": ec.planner.model_copy(update={"n_particles": n, "horizon": k})})
            nc = nc.model_copy(update={"planner": nc.planner.model_copy(update={"n_particles": n, "horizon": k})})
        ev_setup = HumanoidSetup(env_config(cfg, ec.episode_s + ec.lead_in_s).model_dump(mode="json"),
                                 {("dish", 1): (path, "dish")}, {("dish", 1): policy})
        nv_setup = HumanoidSetup(env_config(cfg, spec.time_limit).model_dump(mode="json"),
                                 {"dish": (path, "dish")}, {"dish": policy})

        def evaluate(n: int) -> list[dict]:
            rep = humanoid_following_workers(ev_setup, ec.model_copy(update={"workers": n}))
            return [e.as_dict() for e in rep.episodes]

        def navigate(n: int) -> list[dict]:
            return humanoid_navigation_workers(nv_setup, spec, nc.model_copy(update={"workers": n}))[0]

        for name, fn, episodes in (("evaluate", evaluate, 3 * args.episodes), ("navigate", navigate, args.nav_episodes)):
            load = os.getloadavg()[0]
            walls, cpus, out = {}, {}, {}
            for n in (1, args.workers):
                t0, c0 = time.perf_counter(), _cpu()
                out[n] = fn(n)
                walls[n], cpus[n] = time.perf_counter() - t0, _cpu() - c0
            N = args.workers
            rows.append((name, episodes, walls[1], walls[N], cpus[1], cpus[N], cpus[1] / (cpus[N] / N),
                         cpus[1] / walls[1], _untimed(out[1]) == _untimed(out[N]), load, os.getloadavg()[0]))
    N = args.workers
    # the columns up to the load average are what benchmarks/run.py reads
    print(f"{'row':9} {'eps':>3} {'wall 1':>7} {f'wall {N}':>7} {'ratio':>6} {'same':>5} {'load before/after':>17}   "
          f"{'cpu 1':>6} {f'cpu {N}':>6} {'free-core ratio':>15} {'cores got':>9}  (cores: {os.cpu_count()})")
    for name, eps, w1, wn, c1, cn, free, got, same, l0, l1 in rows:
        print(f"{name:9} {eps:3d} {w1:7.1f} {wn:7.1f} {w1 / wn:5.2f}x {str(same):>5} {l0:8.2f} / {l1:<6.2f}   "
              f"{c1:6.1f} {cn:6.1f} {free:14.2f}x {got:9.2f}")


def _cpu() -> float:
    """CPU seconds of this process and its finished workers."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


if __name__ == "__main__":
    main()
