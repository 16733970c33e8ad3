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
import shutil
from pathlib import Path

from dishctl.rl.card import model_card
from dishctl.rl.checkpoint import load_checkpoint
from dishctl.rl.train import read_log
from dishctl.store import ArtifactKey, ArtifactStore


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
    card = model_card(src, key.id, f"{args.made_by}; exported with benchmarks/export_imitate_reference.py",
                      init=stage_cfg["init"], extra=Path(args.card_extra).read_text() if args.card_extra else None)
    n_t = int(d["n_tasks"])
    with store.writer(key, stage_cfg, [], seed=int(cfg["seed"]), force=True) as w:
        shutil.copy2(src / "latest.pt", w.dir / "latest.pt")
        for png in sorted(src.glob("*.png")):  # e.g. the learning curve the card shows
            shutil.copy2(png, w.dir / png.name)
        with open(src / "train_log.csv", newline="") as fi, open(w.dir / "train_log.csv", "w", newline="") as fo:
            rd = csv.DictReader(fi)  # only the rows the checkpoint has seen
            wr = csv.DictWriter(fo, fieldnames=rd.fieldnames)
            wr.writeheader()
            wr.writerows(r for r in rd if int(float(r["iteration"])) <= int(d["iteration"]))
        (w.dir / "MODEL_CARD.md").write_text(card)
        last = rows[-1]
        w.metrics.update(samples=int(d["samples"]), iterations=int(d["iteration"]), wall_s=round(float(d["wall_s"]), 1),
                         **{f"reward_per_step_t{t}": last[f"reward_per_step_t{t}"] for t in range(n_t)})
    print(w.artifact.path)


if __name__ == "__main__":
    main()
