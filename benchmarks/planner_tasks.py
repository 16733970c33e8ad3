"""The planner proven on a model of known dynamics: the analytic unicycle (dishctl.planning.analytic)
as the internal model, and the true unicycle (30 Hz, yaw-rate noise 0.1 rad/s per step) as the
plant, through the same receding-horizon controller the humanoid uses.

    PYTHONPATH=. .venv/bin/python benchmarks/planner_tasks.py [--particles 1024] [--seeds 10] [--out DIR]

Prints and writes (DIR, default runs/planner_tasks):
    bugtrap: success of the particle planner (4 Hz, K_plan = 50) and of the greedy one-step
             planner over the seeds, time to goal, path length, min clearance; bugtrap.png
    cluttered: the same; cluttered.png
    follow: RMS |ref - true| on the left / straight / right arcs (1 Hz); follow.png
    results.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dishctl.planning.analytic import UnicycleModel, UnicyclePlant, arc_reference  # noqa: E402
from dishctl.planning.config import ControllerConfig, NavigateConfig, PlannerConfig  # noqa: E402
from dishctl.planning.controller import HierarchicalController  # noqa: E402
from dishctl.planning.evaluate import path_errors, plot_following  # noqa: E402
from dishctl.planning.maps import load_map  # noqa: E402
from dishctl.planning.navigate import navigation_metrics, plot_navigation, run_navigation_episode  # noqa: E402
from dishctl.planning.rewards import TrackingReward  # noqa: E402


def navigate(map_name: str, n: int, seeds: list[int], greedy: bool):
    spec = load_map(map_name)
    model = UnicycleModel()
    cfg = NavigateConfig(planner_kind="greedy" if greedy else "particle",
                         planner=NavigateConfig().planner.model_copy(update={"n_particles": n, "u_bound": model.h_max}),
                         controller=ControllerConfig(replan_hz=4.0, stop_on_collision=True))
    rows, results = [], []
    for s in seeds:
        plant = UnicyclePlant(model, spec.start.pose, spec.obstacle_set(), spec.body_radius, yaw_noise_std=0.1, seed=s)
        res = run_navigation_episode(model, plant, spec, cfg, torch.Generator().manual_seed(s))
        rows.append(navigation_metrics(res, spec))
        results.append(res)
    return spec, rows, results


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=1024)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", default="runs/planner_tasks")
    ap.add_argument("--maps", nargs="+", default=["bugtrap", "cluttered"])
    ap.add_argument("--no-follow", action="store_true", help="skip the arc-following part")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.seeds))
    summary: dict = {"particles": args.particles, "seeds": seeds}
    t0 = time.perf_counter()
    for map_name in args.maps:
        summary[map_name] = {}
        for kind in ("particle", "greedy"):
            spec, rows, results = navigate(map_name, args.particles, seeds, kind == "greedy")
            ok = [r for r in rows if r["success"]]
            summary[map_name][kind] = {
                "successes": len(ok), "episodes": len(rows),
                "time_to_goal_mean": float(np.mean([r["time_to_goal"] for r in ok])) if ok else None,
                "path_length_mean": float(np.mean([r["path_length"] for r in ok])) if ok else None,
                "min_clearance": float(min(r["min_clearance"] for r in rows)),
                "collisions": int(sum(r["collisions"] for r in rows)),
            }
            if kind == "particle":
                plot_navigation(results, spec, out / f"{map_name}.png", f"{map_name}: unicycle, particle planner, {args.particles} particles",
                                labels=[f"seed {s}" for s in seeds])
            else:
                plot_navigation(results, spec, out / f"{map_name}_greedy.png", f"{map_name}: unicycle, greedy (one-step) planner",
                                labels=[f"seed {s}" for s in seeds])
            s = summary[map_name][kind]
            print(f"{map_name:10s} {kind:9s} success {s['successes']}/{s['episodes']}  time to goal {s['time_to_goal_mean']}  "
                  f"path {s['path_length_mean']}  min clearance {s['min_clearance']:.3f} m  collisions {s['collisions']}")
    model = UnicycleModel()
    if args.no_follow:
        (out / "results.json").write_text(json.dumps(summary, indent=2))
        return
    summary["follow"] = {}
    follow_results = []
    for task, w in (("left", 0.5), ("straight", 0.0), ("right", -0.5)):
        rms = []
        for s in seeds:
            ref = arc_reference((0.0, 0.0, 0.0), model.speed, w, 16.0, 0.1)
            plant = UnicyclePlant(model, (0.0, 0.0, 0.0), yaw_noise_std=0.1, seed=s)
            ctl = HierarchicalController(model, PlannerConfig(n_particles=args.particles, u_bound=model.h_max),
                                         ControllerConfig(replan_hz=1.0), torch.Generator().manual_seed(s))
            res = ctl.run(plant, TrackingReward(ref, 0.1), 10.0, reference=ref)
            res.info["ref_dt"] = 0.1
            e = path_errors(res, ref, 0.1, 0.1)
            rms.append(e)
            if s == 0:
                follow_results.append(res)
        summary["follow"][task] = {k: {"mean": float(np.mean([e[k] for e in rms])), "max": float(np.max([e[k] for e in rms]))}
                                   for k in ("ref_true", "plan_ref", "plan_true")}
        f = summary["follow"][task]
        print(f"follow {task:8s} |ref-true| mean {f['ref_true']['mean']:.4f} max {f['ref_true']['max']:.4f}   "
              f"|plan-ref| {f['plan_ref']['mean']:.4f}   |plan-true| {f['plan_true']['mean']:.4f}  (RMS m over {len(seeds)} seeds)")
    plot_following(follow_results, out / "follow.png", "unicycle: left / straight / right arcs (seed 0)")
    summary["wall_s"] = time.perf_counter() - t0
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {out}/ (results.json, bugtrap.png, bugtrap_greedy.png, cluttered.png, cluttered_greedy.png, follow.png) in {summary['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
