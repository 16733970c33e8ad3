"""The long imitate run on the humanoid (issue 4 "Must show"), as a resumable script.

    PYTHONPATH=. .venv/bin/python benchmarks/imitate_long_run.py --out runs/imitate_long [--resume]

Warm-started from DeepMimic's humanoid3d_walk on the three walker tasks (left / straight / right,
h = -1 / 0 / +1), 2 local workers, checkpoints every `checkpoint_every` iterations into --out
(latest.pt, ckpt_*.pt, train_log.csv). Kill it any time; rerun with --resume to continue exactly.
This is what `dishctl imitate --init deepmimic:humanoid3d_walk` runs once the CLI is wired, with
the settings below as its config overrides (they are printed at start).
"""

from __future__ import annotations

import argparse
import json
import math
import time

from dishctl.rl.config import ImitateConfig
from dishctl.rl.train import train

LONG_RUN = {
    "total_samples": 20_000_000,
    "checkpoint_every": 8,
    "seed": 1,
    "ppo": {
        # the observations: small exploration and actor steps keep the warm-started gait,
        # the critics (DeepMimic's walk critic copied per task) are warmed up first
        "exploration": {"noise_beg": 0.02, "noise_end": 0.02, "rate_beg": 1.0, "rate_end": 0.2},
        "actor_opt": {"kind": "adam", "lr": 5e-6, "momentum": 0.9, "weight_decay": 5e-4},
        "h_lr_scale": 10.0,
        "critic_warmup_iters": 8,
    },
    "sampler": {"backend": "local", "n_workers": 2, "envs_per_worker": 2},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/imitate_long")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--smoke", action="store_true", help="2 tiny iterations inline, to check the wiring")
    args = ap.parse_args()
    over = json.loads(json.dumps(LONG_RUN))
    if args.smoke:
        over.update(total_samples=1024, checkpoint_every=1)
        over["ppo"].update(batch_size=512, minibatch_size=256, critic_warmup_iters=1)
        over["sampler"] = {"backend": "inline", "n_workers": 1, "envs_per_worker": 2}
    cfg = ImitateConfig.model_validate(over)
    print("config overrides:", json.dumps(over), flush=True)
    t0 = time.time()

    def progress(done, total, desc="", **info):
        ret = " ".join(f"{k}={v:.3f}" for k, v in info.items() if isinstance(v, float) and math.isfinite(v))
        print(f"[{time.time() - t0:7.0f}s] {desc} samples={int(done)}/{int(total)} it={info.get('iteration')} {ret}",
              flush=True)

    res = train(cfg, args.out, init="deepmimic:humanoid3d_walk", resume=args.resume, progress=progress)
    print("finished", res.iteration, res.samples, res.checkpoint, flush=True)


if __name__ == "__main__":
    main()
