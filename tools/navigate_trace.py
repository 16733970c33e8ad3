"""Why navigation episodes fail: per episode, the first obstacle contact against the fall, the plan in
force at contact (its planned clearance, crash count, ESS), the commands of the last 1.5 s, and over
all plans the planned-vs-executed root error 0.5 s and 1 s after the plan. The env, map and
controller of `dishctl navigate`; episode e is seeded with --seed + e.

    .venv/bin/python -m tools.navigate_trace --map cluttered --policy CKPT --model MODEL_PT \
        [--episodes 6] [--seed 5000] [--set planner.temperature=100 ...] [--plans 3]

`--plans N` also lists, for the first N episodes, every plan from 3 s before the first contact:
the clearance now and along the planned mean path, the planned crash steps (-expected return / 1e5),
the first command and the ESS.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", default="cluttered")
    ap.add_argument("--policy", required=True, help="policy checkpoint file")
    ap.add_argument("--model", required=True, help="DISH model file")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--plans", type=int, default=0)
    ap.add_argument("--config", default=str(REPO / "configs" / "humanoid.yaml"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a navigate field (YAML value)")
    a = ap.parse_args(argv)

    import torch

    from dishctl.config import load_run_config
    from dishctl.configio import override, parse_overrides
    from dishctl.latent.io import load_model
    from dishctl.planning.maps import load_map
    from dishctl.planning.navigate import humanoid_navigation
    from dishctl.rl.playback import load_policy
    from stages._inputs import make_env

    cfg = load_run_config(a.config)
    spec = load_map(a.map)
    sets = parse_overrides(a.set)
    nc = override(cfg.navigate, {"map": a.map, "episodes": a.episodes, "seed": a.seed, **sets})
    torch.set_num_threads(nc.num_threads)
    env = make_env(cfg, spec.time_limit)
    try:
        model = load_model(a.model).eval()
        rows, results, _ = humanoid_navigation(model, env, load_policy(a.policy), spec, nc)
    finally:
        env.close()
    geo = spec.obstacle_set()

    def clearance(xy: np.ndarray) -> np.ndarray:
        return geo.distance(torch.as_tensor(np.asarray(xy, dtype=np.float32))).numpy()

    errs: dict[int, list[float]] = {5: [], 10: []}
    steps_per_model = max(1, int(round(float(model.dt) * cfg.env.control_hz)))
    last = max(1, int(round(1.5 * cfg.env.control_hz)))  # control steps in 1.5 s
    for r, res in zip(rows, results):
        t, P, h = res.t, res.poses, res.commands[:, 0]
        first = float(t[1:][res.contacts][0]) if res.contacts.any() else None
        for pl in res.plans:
            k0 = int(np.searchsorted(t, pl.t - 1e-6))
            for s in errs:
                k = k0 + steps_per_model * s
                if k < len(P) and s < len(pl.path):
                    errs[s].append(float(np.linalg.norm(pl.path[s, :2] - P[k, :2])))
        at = ""
        if first is not None:
            before = [pl for pl in res.plans if pl.t <= first + 1e-6]
            if before:
                pl = before[-1]
                c = clearance(pl.path[:, :2])
                at = (f"; plan at contact: clearance min {c.min():.2f} m at step {int(c.argmin())}, "
                      f"crash steps {-pl.expected_return / 1e5:.1f}, ESS {pl.ess_min:.3f}")
        tail = h[-last:]
        print(f"seed {r['seed']}: success {r['success']}, fell {r['fell']} at {r['fall_time']}, "
              f"first contact {first if first is None else round(first, 2)}, min clearance {clearance(P[:, :2]).min():.2f} m; "
              f"h over the last 1.5 s: mean {tail.mean():+.2f}, std {tail.std():.2f}, max |h| {np.abs(tail).max():.2f}{at}")
    if errs[10]:
        print(f"planned vs executed root after 0.5 s: {np.mean(errs[5]):.3f} m, after 1 s: {np.mean(errs[10]):.3f} m "
              f"({len(errs[10])} plans)")
    for res in results[: a.plans]:
        first = float(res.t[1:][res.contacts][0]) if res.contacts.any() else float(res.t[-1])
        print(f"--- plans before the first contact at {first:.2f} s")
        for pl in res.plans:
            if first - 3.0 <= pl.t <= first + 0.3:
                c = clearance(pl.path[:, :2])
                print(f"t {pl.t:5.2f}: clearance now {c[0]:.2f}, planned min {c.min():.2f} at step {int(c.argmin())}, "
                      f"crash steps {-pl.expected_return / 1e5:5.1f}, u0 {pl.u[0, 0]:+.2f}, ESS {pl.ess_min:.3f}")


if __name__ == "__main__":
    main()
