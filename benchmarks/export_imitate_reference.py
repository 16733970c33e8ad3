"""Copy an imitate training folder (latest.pt + train_log.csv) into the artifact store as a
reference artifact with a manifest and a MODEL_CARD.md, so later work can resume or warm-start it.

    PYTHONPATH=. .venv/bin/python benchmarks/export_imitate_reference.py --src runs/imitate_long \
        --root artifacts --run reference [--card-extra notes.md]

Result: artifacts/reference/iter-1/imitate/ (id 'reference/iter-1/imitate'), usable as
`dishctl imitate --init reference/iter-1/imitate` or resumable by copying latest.pt into a run.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
from pathlib import Path

from dishctl.rl.checkpoint import load_checkpoint
from dishctl.rl.train import read_log
from dishctl.store import ArtifactKey, ArtifactStore


def _fmt(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", required=True)
    ap.add_argument("--root", default="artifacts")
    ap.add_argument("--run", default="reference")
    ap.add_argument("--card-extra", default=None, help="markdown file appended to the model card")
    ap.add_argument("--init", default=None, help="warm start of the run, when the checkpoint does not record it")
    ap.add_argument("--made-by", default="`PYTHONPATH=. .venv/bin/python benchmarks/imitate_long_run.py --out runs/imitate_long` "
                    "(resumable with --resume)", help="markdown: the commands that made the checkpoint")
    args = ap.parse_args()
    src = Path(args.src)
    d = load_checkpoint(src / "latest.pt")
    cfg = json.loads(d["config"])
    rows = [r for r in read_log(src / "train_log.csv") if r["iteration"] <= d["iteration"]]
    store = ArtifactStore(args.root)
    key = ArtifactKey(run=args.run, iteration=int(cfg["iteration"]), stage="imitate")
    stage_cfg = {"imitate": {k: v for k, v in cfg.items() if k not in ("total_samples", "max_wall_s")},
                 "env": json.loads(d["env"]["config"]), "init": json.loads(d["init"]).get("init") or args.init}
    # windowed curve for the card: means over blocks of iterations
    n_t = int(d["n_tasks"])
    block = max(1, len(rows) // 12)
    lines = ["| samples | wall [min] | " + " | ".join(f"return t{t}" for t in range(n_t)) + " | "
             + " | ".join(f"reward/step t{t}" for t in range(n_t)) + " | "
             + " | ".join(f"ep. length [s] t{t}" for t in range(n_t)) + " | "
             + " | ".join(f"eval yaw [deg/s] t{t}" for t in range(n_t)) + " |",
             "|---" * (2 + 4 * n_t) + "|"]
    for i in range(0, len(rows), block):
        b = rows[i:i + block]
        def m(k):
            v = [r[k] for r in b if not math.isnan(r[k])]
            return sum(v) / len(v) if v else float("nan")
        lines.append(f"| {int(b[-1]['samples'])} | {b[-1]['wall_s'] / 60:.1f} | "
                     + " | ".join(f"{m(f'return_t{t}'):.1f}" for t in range(n_t)) + " | "
                     + " | ".join(_fmt(m(f"reward_per_step_t{t}")) for t in range(n_t)) + " | "
                     + " | ".join(_fmt(m(f"ep_len_s_t{t}")) for t in range(n_t)) + " | "
                     + " | ".join(_fmt(m(f"eval_yaw_dps_t{t}")) for t in range(n_t)) + " |")
    card = [
        f"# imitate reference: {key.id}", "",
        "Command-conditioned low-level policy pi(a|s,h) (DISH iteration 1, h = w^T onehot(t), "
        f"w = {d['command_weights']}) trained with multi-task PPO (dishctl.rl) on the DeepMimic humanoid in pybullet, "
        "tasks 0/1/2 = the walker clips turn_left1 / 0walk_forward / turn_right1.", "",
        f"- warm start: {stage_cfg['init']} (first layer extended with zero weights for h, walk critic copied per task)",
        f"- samples: {d['samples']}, iterations: {d['iteration']}, wall time: {d['wall_s'] / 3600:.2f} h "
        f"on a shared 2-core machine, worker restarts: {d.get('restarts', 0)}",
        f"- made by: {args.made_by}; exported with benchmarks/export_imitate_reference.py",
        "- resume: copy latest.pt and train_log.csv into an output folder and run train(..., resume=True) "
        "with the config in manifest.json (only total_samples may change); warm start: --init " + key.id,
        "- files: latest.pt (actor, per-task critics, normalisers, optimiser states, RNG state, sample count; "
        "torch.load(weights_only=True)), train_log.csv (one row per PPO iteration)", "",
        "## Config (non-default PPO settings)", "", "```json",
        json.dumps({"ppo": {k: cfg["ppo"][k] for k in ("exploration", "actor_opt", "critic_opt", "h_lr_scale",
                                                        "critic_warmup_iters", "batch_size", "minibatch_size")},
                    "sampler": cfg["sampler"], "seed": cfg["seed"]}, indent=1), "```", "",
        "## Curve (block means of the training log)", "", *lines, "",
    ]
    if args.card_extra:
        card += [Path(args.card_extra).read_text()]
    with store.writer(key, stage_cfg, [], seed=int(cfg["seed"]), force=True) as w:
        shutil.copy2(src / "latest.pt", w.dir / "latest.pt")
        for png in sorted(src.glob("*.png")):  # e.g. the learning curve the card shows
            shutil.copy2(png, w.dir / png.name)
        with open(src / "train_log.csv", newline="") as fi, open(w.dir / "train_log.csv", "w", newline="") as fo:
            rd = csv.DictReader(fi)  # only the rows the checkpoint has seen
            wr = csv.DictWriter(fo, fieldnames=rd.fieldnames)
            wr.writeheader()
            wr.writerows(r for r in rd if int(float(r["iteration"])) <= int(d["iteration"]))
        (w.dir / "MODEL_CARD.md").write_text("\n".join(card) + "\n")
        last = rows[-1]
        w.metrics.update(samples=int(d["samples"]), iterations=int(d["iteration"]), wall_s=round(float(d["wall_s"]), 1),
                         **{f"reward_per_step_t{t}": last[f"reward_per_step_t{t}"] for t in range(n_t)})
    print(w.artifact.path)


if __name__ == "__main__":
    main()
