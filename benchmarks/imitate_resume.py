"""Continue an imitate run from its checkpoint folder with exactly its own config (only the sample
budget and the time box change), e.g. the winner of the walker ablation into the long run.

    PYTHONPATH=. .venv/bin/python benchmarks/imitate_resume.py --src artifacts/abl-A/iter-1/imitate \
        --out runs/walker-final --minutes 70

--src is copied into --out once (latest.pt, train_log.csv); later calls resume --out itself, so the
command can be rerun after a kill. The config and env config come from the checkpoint, not from
the YAML profiles, so edits to the profiles since the run started cannot change it. This is what
`dishctl imitate` does when it extends a finished run, minus the store's staleness check (which
would restart from the warm start if any config field had been added since).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from dishctl.rl.checkpoint import load_checkpoint
from dishctl.rl.config import ImitateConfig
from dishctl.rl.train import train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--minutes", type=float, required=True, help="time box of this call")
    ap.add_argument("--total-samples", type=int, default=1_000_000_000)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "latest.pt").is_file():
        for name in ("latest.pt", "train_log.csv"):
            shutil.copy2(Path(a.src) / name, out / name)
    d = load_checkpoint(out / "latest.pt")
    cfg = ImitateConfig.model_validate({**json.loads(d["config"]), "total_samples": a.total_samples,
                                        "max_wall_s": a.minutes * 60})
    env_cfg = json.loads(d["env"]["config"])
    print(f"resuming {out}: iteration {d['iteration']}, {d['samples']:,} samples; {a.minutes:.0f} min box", flush=True)
    res = train(cfg, out, resume=True, env_config=env_cfg)
    print(f"stopped at iteration {res.iteration}, {res.samples:,} samples, {res.wall_s / 60:.1f} min of training in all")


if __name__ == "__main__":
    main()
