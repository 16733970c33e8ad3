"""Planner settings for navigation with the humanoid, compared on the same episodes: each variant
overrides `navigate.*` fields of the profile and runs the same seeds on a map with a shipped policy
and DISH model (read-only), as `dishctl navigate` does (same env, map, controller, metrics).

    PYTHONPATH=. .venv/bin/python benchmarks/navigate_ablation.py --variant base --map cluttered \
        [--iter 2] [--episodes 10] [--seed 5000] [--out results.json]
    PYTHONPATH=. .venv/bin/python benchmarks/navigate_ablation.py --table results-*.json

`--policy CKPT` / `--model MODEL_PT` replace the shipped policy checkpoint / DISH model by files
(e.g. a replaced artifact's `latest.pt` under `.replaced/`), and `--label` names the pair in the table.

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
    "ubound1.0": ("commands bounded to |h| <= 1 (the iteration-1 tasks' range)", {"planner.u_bound": 1.0}),
    "ubound1.2": ("commands bounded to |h| <= 1.2", {"planner.u_bound": 1.2}),
    "margin0.15": ("planned positions crash 0.15 m beyond the body radius", {"clearance_margin": 0.15}),
    "margin0.3": ("planned positions crash 0.3 m beyond the body radius", {"clearance_margin": 0.3}),
    "ubound1.0+margin0.15": ("|h| <= 1 and a 0.15 m margin", {"planner.u_bound": 1.0, "clearance_margin": 0.15}),
    "depth1": ("crash penalty graded by depth inside the inflated obstacle (crash_depth_weight 1)", {"crash_depth_weight": 1.0}),
    "depth1+ubound1.0": ("graded crash penalty and |h| <= 1", {"crash_depth_weight": 1.0, "planner.u_bound": 1.0}),
    "noise0.3": ("exploration noise 0.3 (in h units) around the warm start", {"planner.noise_scale": 0.3}),
    "temp30": ("particle temperature 30 (NavigateConfig: 100; the humanoid profile ran at 1 before 2026-12-17 late)", {"planner.temperature": 30.0}),
    "temp100": ("particle temperature 100 (NavigateConfig's default since 2026-12-17 late)", {"planner.temperature": 100.0}),
    "noise0.5+ubound1.0": ("exploration noise 0.5 and |h| <= 1", {"planner.noise_scale": 0.5, "planner.u_bound": 1.0}),
    "temp50": ("particle temperature 50", {"planner.temperature": 50.0}),
    "temp300": ("particle temperature 300", {"planner.temperature": 300.0}),
    "temp1000": ("particle temperature 1000", {"planner.temperature": 1000.0}),
    "temp100+ubound1.0": ("temperature 100 and |h| <= 1", {"planner.temperature": 100.0, "planner.u_bound": 1.0}),
    "temp100+mode": ("temperature 100 and the best particle's mode", {"planner.temperature": 100.0, "planner.select": "mode"}),
    "temp100+depth1": ("temperature 100 and the graded crash penalty", {"planner.temperature": 100.0, "crash_depth_weight": 1.0}),
    "temp100+noise0.5": ("temperature 100 and exploration noise 0.5", {"planner.temperature": 100.0, "planner.noise_scale": 0.5}),
    "mode": ("u* from the best particle's mode (planner.select 'mode', radius 0.5 m)", {"planner.select": "mode"}),
    "mode+ubound1.0": ("the best particle's mode and |h| <= 1", {"planner.select": "mode", "planner.u_bound": 1.0}),
}


def run(variant: str, map_name: str, iteration: int, episodes: int, seed: int, config: str,
        policy: str | None = None, model_path: str | None = None, label: str = "shipped",
        sets: dict | None = None) -> dict:
    import torch

    from dishctl.config import load_run_config
    from dishctl.configio import override
    from dishctl.planning.maps import load_map
    from dishctl.planning.navigate import humanoid_navigation, summarise
    from dishctl.store import ArtifactStore
    from stages._inputs import load_internal_model, make_env, policy_act

    cfg = load_run_config(config)
    nc = override(cfg.navigate, {"map": map_name, "episodes": episodes, "seed": seed, **VARIANTS[variant][1], **(sets or {})})
    torch.set_num_threads(nc.num_threads)
    store = ArtifactStore(REPO / "artifacts")
    spec = load_map(map_name)
    act = policy_act(policy, None) if policy else policy_act(None, store.get(f"reference/iter-{iteration}/imitate"))
    if model_path:
        from dishctl.latent.io import load_model

        model = load_model(model_path).eval()
    else:
        model = load_internal_model(store.get(f"reference/iter-{iteration}/fit-latent-{nc.model}"), nc.model, "cpu")
    # the env reports the features the model reads (e.g. a 'vel90_step' model's step-mean root motion)
    cfg = override(cfg, {"env.features": model.meta.feature_set})
    env = make_env(cfg, spec.time_limit)
    t0 = time.perf_counter()
    try:
        rows, results, _ = humanoid_navigation(model, env, act, spec, nc)
    finally:
        env.close()
    s = summarise(rows)
    what = VARIANTS[variant][0] + "".join(f"; {k} = {v}" for k, v in (sets or {}).items())
    name = variant + "".join(f"+{k.split('.')[-1]}={v}" for k, v in (sets or {}).items())
    return {"variant": name, "what": what, "map": map_name, "iteration": iteration, "label": label,
            "policy": policy or f"reference/iter-{iteration}/imitate", "model": model_path or f"reference/iter-{iteration}/fit-latent-{nc.model}",
            "episodes": episodes, "seed": seed, "summary": s.get("summary", s), "rows": rows,
            "wall_s": time.perf_counter() - t0}


def table(paths: list[str]) -> str:
    out = ["| map | policy / model | variant | what | success | collisions | falls | time to goal [s] | wall [s] |",
           "|---|---|---|---|---|---|---|---|---|"]
    for p in paths:
        r = json.loads(Path(p).read_text())
        s = r["summary"]
        ttg = s.get("time_to_goal_mean")
        out.append(f"| {r['map']} | {r.get('label', 'shipped')} | {r['variant']} | {r['what']} | {s['successes']}/{s['episodes']} | {s['collisions']} | "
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
    ap.add_argument("--policy", default=None, help="policy checkpoint file (default: the shipped iteration's imitate)")
    ap.add_argument("--model", default=None, help="DISH model file (default: the shipped iteration's fit-latent-dish)")
    ap.add_argument("--label", default="shipped", help="name of the policy / model pair in the table")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="also override a navigate field on top of the variant (YAML value), e.g. planner.temperature=30")
    ap.add_argument("--table", nargs="*", default=None, help="print the table of these result files")
    a = ap.parse_args()
    if a.table is not None:
        print(table(a.table))
        return
    from dishctl.configio import parse_overrides

    sets = parse_overrides(a.set)
    r = run(a.variant, a.map, a.iter, a.episodes, a.seed, a.config, a.policy, a.model, a.label, sets)
    print(table_from(r))
    if a.out:
        Path(a.out).write_text(json.dumps(r, indent=1, default=float))


def table_from(r: dict) -> str:
    s = r["summary"]
    return (f"{r['map']} {r.get('label', 'shipped')} {r['variant']}: {s['successes']}/{s['episodes']} reached, {s['collisions']} collisions, "
            f"{s['falls']} falls, {r['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
