"""The evaluation protocol's lead-in, A/B: the same (policy, internal model) pairs evaluated with
`evaluate.lead_in_s` = 0 (the first plan from the reset frame, before 2026-12-17) and 1 s (the
default), side by side on the same episode seeds.

    nice -n 19 .venv/bin/python benchmarks/evaluate_protocol.py \
        --pair LABEL POLICY.pt MODEL.pt [--pair ...] [--lead-in 0,1] [--episodes 10] [--out r.json] \
        [--set planner.temperature=10 ...]

Per pair and lead-in: falls and the mean ± std over episodes of ref-true, plan-ref, plan-true,
the cross-track part of ref-true and the pace (speed / clip's), over all three tasks (Table Comp1's
cells; over the episodes that did not fall where some fell). Everything else is `configs/humanoid.yaml`'s
`evaluate` section (1024 particles, 1 Hz, 10 s), with `--set` overriding its fields for every row
(e.g. another planner temperature: run once per setting, on the same seeds).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pair", nargs=3, action="append", metavar=("LABEL", "POLICY", "MODEL"), required=True)
    ap.add_argument("--lead-in", default="0,1")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override an evaluate field (YAML value)")
    a = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from dishctl.config import RunConfig
    from dishctl.configio import load_config, override, parse_overrides
    from dishctl.latent.io import load_model
    from dishctl.planning.evaluate import humanoid_following
    from dishctl.rl.playback import load_policy
    from stages._inputs import make_env

    cfg = load_config(RunConfig, "configs/humanoid.yaml")
    leads = [float(v) for v in a.lead_in.split(",")]
    sets = parse_overrides(a.set)
    env = make_env(cfg, cfg.evaluate.episode_s + max(leads))
    models = {label: load_model(m).eval() for label, _, m in a.pair}
    policies = {label: load_policy(p) for label, p, _ in a.pair}
    out: dict = {"pairs": a.pair, "episodes": a.episodes, "set": sets, "rows": []}
    print("| pair | lead-in [s] | falls | ref-true | plan-ref | plan-true | cross-track | speed / clip's |")
    print("|---|---|---|---|---|---|---|---|")
    for lead in leads:
        ec = override(cfg.evaluate, {**sets, "lead_in_s": lead, "episodes": a.episodes, "plots": False})
        rep = humanoid_following(models, env, policies, ec)
        for label in models:
            eps = [e for e in rep.episodes if e.model == label]
            ok = [e for e in eps if not e.fell]

            def ms(k, rows):
                v = np.array([getattr(e, k) for e in rows], dtype=float)
                v = v[np.isfinite(v)]
                return (float(v.mean()), float(v.std())) if v.size else (float("nan"), float("nan"))

            row = {"pair": label, "lead_in_s": lead, "falls": sum(e.fell for e in eps), "episodes": len(eps),
                   **{k: ms(k, ok) for k in ("ref_true", "plan_true", "ref_cross", "speed")}, "plan_ref": ms("plan_ref", eps)}
            out["rows"].append(row)
            cells = " | ".join(f"{row[k][0]:.3f} ± {row[k][1]:.3f}" for k in ("ref_true", "plan_ref", "plan_true", "ref_cross", "speed"))
            print(f"| {label} | {lead:g} | {row['falls']}/{row['episodes']} | {cells} |", flush=True)
    env.close()
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(out, fh, indent=2)
    return out


if __name__ == "__main__":
    main()
