"""A fitted model's ELBO episode by episode: is a low held-out ELBO the model's, or the split's?

    PYTHONPATH=. .venv/bin/python benchmarks/elbo_by_episode.py artifacts/reference/iter-2/fit-latent-dish \
        artifacts/reference/iter-2/collect-rollouts/rollouts.h5 [more rollouts.h5 ...]

For each rollout file: the model's ELBO (at its own R or at `--R`, nats per window, the held-out metric
of `fit-latent`) on every episode's windows, and its window-weighted mean, median and 10th percentile
over episodes. The first file should be the rollouts the model was fitted on: for it, also the mean
over the artifact's held-out episodes against the training ones, and each held-out episode's value.
Read-only; one seed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("fit", help="a fit-latent artifact folder (model.pt, manifest.json)")
    ap.add_argument("rollouts", nargs="+", help="rollouts.h5 files")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--R", type=int, default=None, help="path-integral passes of the ELBO (default: the model's own; "
                    "e.g. 4 for a model fitted at the authors' R = 1)")
    a = ap.parse_args()

    import torch

    from dishctl.latent.io import load_model
    from dishctl.latent.rollouts import read_windows
    from dishctl.latent.train import WindowTensors, evaluate
    from dishctl.registry import DISH

    torch.set_num_threads(a.threads)
    fit = Path(a.fit)
    man = json.loads((fit / "manifest.json").read_text())
    model = load_model(fit / "model.pt").eval()
    kw = {} if a.R is None else {"R": a.R}
    if kw and model.kind != DISH:
        ap.error(f"--R is for DISH models; {fit} is {model.kind!r}")
    held = set(man.get("extra", {}).get("held_out_episodes", []))
    for i, path in enumerate(a.rollouts):
        ws = read_windows(path)
        eps = np.unique(ws.episode)
        el, n = np.zeros(len(eps)), np.zeros(len(eps))
        for j, e in enumerate(eps):
            sub = ws.subset(np.flatnonzero(ws.episode == e))
            el[j], n[j] = evaluate(model, WindowTensors(sub, model), seed=0, **kw)["elbo"], len(sub)
        print(f"{path}: {len(eps)} episodes; ELBO window-weighted {float((el * n).sum() / n.sum()):.1f}, "
              f"median {float(np.median(el)):.1f}, 10th percentile {float(np.percentile(el, 10)):.1f}, min {float(el.min()):.1f}")
        if held and i == 0:
            hm = np.isin(eps, sorted(held))
            if hm.any() and (~hm).any():
                print(f"  held-out episodes {float((el[hm] * n[hm]).sum() / n[hm].sum()):.1f}, "
                      f"training episodes {float((el[~hm] * n[~hm]).sum() / n[~hm].sum()):.1f}; held-out each: "
                      + ", ".join(f"{int(e)}: {v:.1f}" for e, v in zip(eps[hm], el[hm])))


if __name__ == "__main__":
    main()
