"""Planner settings for navigation with the humanoid, compared on the same episodes: each variant
overrides `navigate.*` fields of the profile and runs the same seeds on a map with a shipped policy
and DISH model (read-only), as `dishctl navigate` does (same env, map, controller, metrics).

    PYTHONPATH=. .venv/bin/python benchmarks/navigate_ablation.py --variant base --map cluttered \
        [--iter 2] [--episodes 10] [--seed 5000] [--out results.json]
    PYTHONPATH=. .venv/bin/python benchmarks/navigate_ablation.py --table results-*.json

Variants (VARIANTS below): `base` is the profile; the others change one thing each. Episode e
starts from the map's start with seed `--seed + e` for every variant, so a row differs from another
only by the planner setting. Reported per variant: successes, collisions (contact events), falls,
mean time to goal, and plan time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

VARIANTS: dict[str, tuple[str, dict]] = {
    "base": ("the profile (1024 particles, noise 1, 4 Hz, 1 pass)", {}),
    "noise0.5": ("exploration noise 0.5 (in h units) around the warm start", {"planner.noise_scale": 0.5}),
    "iters2": ("two filter passes, the second around the first's plan", {"planner.iterations": 2}),
    "hz2": ("replanning at 2 Hz", {"controller.replan_hz": 2.0}),
}


def run(variant: str, map_name: str, iteration: int, episodes: int, seed: int, config: str) -> dict:
    import torch

    from dishctl.config import load_run_config
    from dishctl.configio import override
    from dishctl.planning.maps import load_map
    from dishctl.planning.navigate import humanoid_navigation, summarise
    from dishctl.store import ArtifactStore
    from stages._inputs import load_internal_model, make_env, policy_act

    cfg = load_run_config(config)
    nc = override(cfg.navigate, {"map": map_name, "episodes": episodes, "seed": seed, **VARIANTS[variant][1]})
    torch.set_num_threads(nc.num_threads)
    store = ArtifactStore(REPO / "artifacts")
    spec = load_map(map_name)
    act = policy_act(None, store.get(f"reference/iter-{iteration}/imitate"))
    model = load_internal_model(store.get(f"reference/iter-{iteration}/fit-latent-{nc.model}"), nc.model, "cpu")
    env = make_env(cfg, spec.time_limit)
    t0 = time.perf_counter()
    try:
        rows, results, _ = humanoid_navigation(model, env, act, spec, nc)
    finally:
        env.close()
    s = summarise(rows)
    return {"variant": variant, "what": VARIANTS[variant][0], "map": map_name, "iteration": iteration,
            "episodes": episodes, "seed": seed, "summary": s.get("summary", s), "rows": rows,
            "wall_s": time.perf_counter() - t0}


def table(paths: list[str]) -> str:
    out = ["| map | variant | what | success | collisions | falls | time to goal [s] | wall [s] |",
           "|---|---|---|---|---|---|---|---|"]
    for p in paths:
        r = json.loads(Path(p).read_text())
        s = r["summary"]
        ttg = s.get("time_to_goal_mean")
        out.append(f"| {r['map']} | {r['variant']} | {r['what']} | {s['successes']}/{s['episodes']} | {s['collisions']} | "
                   f"{s['falls']} | {'-' if ttg is None else f'{ttg:.1f}'} | {r['wall_s']:.0f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", choices=sorted(VARIANTS), default="base")
    ap.add_argument("--map", default="cluttered")
    ap.add_argument("--iter", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--config", default=str(REPO / "configs" / "humanoid.yaml"))
    ap.add_argument("--out", default=None)
    ap.add_argument("--table", nargs="*", default=None, help="print the table of these result files")
    a = ap.parse_args()
    if a.table is not None:
        print(table(a.table))
        return
    r = run(a.variant, a.map, a.iter, a.episodes, a.seed, a.config)
    print(table_from(r))
    if a.out:
        Path(a.out).write_text(json.dumps(r, indent=1, default=float))


def table_from(r: dict) -> str:
    s = r["summary"]
    return (f"{r['map']} {r['variant']}: {s['successes']}/{s['episodes']} reached, {s['collisions']} collisions, "
            f"{s['falls']} falls, {r['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
