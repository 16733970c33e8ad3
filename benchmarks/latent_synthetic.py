"""The internal models on a system with known ground truth (`dishctl.latent.synthetic`), side by side.

Fits DISH (APIAE, trained with R = 4 and with R = 1) and the baselines sas', shs', zaz' on the same
synthetic windows and prints two tables:

1. held-out ELBO [nats/window] of the two DISH models, each evaluated with R = 1 and R = 4
   (the paper's reason for APIAE: the adaptation tightens the bound);
2. every model: held-out reconstruction RMS and open-loop prediction RMS at steps 1, 5, 10 under
   held-out (sinusoidal) command sequences, in units of the feature std, with the mean predictor
   and the observation-noise floor for scale.

    .venv/bin/python benchmarks/latent_synthetic.py                   # ~10 CPU-minutes
    .venv/bin/python benchmarks/latent_synthetic.py --steps 600 --csv out.csv
"""

from __future__ import annotations

import argparse
import time

import torch

from dishctl.latent.config import APIAEConfig, FitLatentConfig
from dishctl.latent.synthetic import SyntheticSystem, make_windowsets, open_loop_errors
from dishctl.latent.train import WindowTensors, evaluate, fit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2500, help="optimiser steps per DISH model")
    ap.add_argument("--baseline-steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--L", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--csv", default=None, help="also write table 2 as CSV")
    args = ap.parse_args()
    torch.set_num_threads(1)
    system = SyntheticSystem(n_x=12, seed=args.seed)
    train, held = make_windowsets(system, seed=args.seed)

    def cfg(model: str, steps: int, R: int = 4) -> FitLatentConfig:
        epochs = max(1, steps * args.batch // len(train))
        return FitLatentConfig(model=model, apiae=APIAEConfig(L=args.L, R=R), epochs=epochs, batch_size=args.batch,
                               eval_every=max(1, epochs // 10), lr=args.lr, num_threads=1, seed=args.seed)

    results = {}
    for name, c in [("DISH (R=4)", cfg("dish", args.steps, 4)), ("DISH (R=1)", cfg("dish", args.steps, 1)),
                    ("sas'", cfg("sas", args.baseline_steps)), ("shs'", cfg("shs", args.baseline_steps)),
                    ("zaz'", cfg("zaz", args.baseline_steps))]:
        t0 = time.process_time()
        results[name] = fit(train, held, c)
        print(f"fitted {name:11s} in {time.process_time() - t0:6.1f} CPU s", flush=True)

    ho = WindowTensors(held, results["DISH (R=4)"].model)
    print("\nTable 1: held-out ELBO [nats/window], " f"{len(held)} windows (higher is better)")
    print(f"{'model':14s} {'eval R=1':>10s} {'eval R=4':>10s}")
    for name in ("DISH (R=4)", "DISH (R=1)"):
        m = results[name].model
        vals = []
        for R in (1, 4):
            m.cfg.R = R
            vals.append(evaluate(m, ho, seed=7)["elbo"])
        print(f"{name:14s} {vals[0]:10.2f} {vals[1]:10.2f}")

    print("\nTable 2: held-out reconstruction and open-loop prediction RMS (fraction of feature std)")
    print(f"{'model':14s} {'recon':>7s} {'open-loop k=1':>14s} {'k=5':>6s} {'k=10':>6s}")
    rows = []
    e = None
    for name, res in results.items():
        e = open_loop_errors(res.model, system, train.x_mean, train.x_std)
        rec = res.metrics["held_recon_rms"]
        rows.append((name, rec, *e["model"][[0, 4, 9]]))
        print(f"{name:14s} {rec:7.3f} {e['model'][0]:14.2f} {e['model'][4]:6.2f} {e['model'][9]:6.2f}")
    print(f"{'mean predictor':14s} {1.0:7.3f} {e['mean'][0]:14.2f} {e['mean'][4]:6.2f} {e['mean'][9]:6.2f}")
    print(f"{'noise floor':14s} {e['noise'][0]:7.3f}")
    vae = results["zaz'"].metrics.get("held_vae_recon_rms", float("nan"))
    print("recon: DISH = posterior-mean reconstruction of the window; sas'/shs' = K-step rollout from the first "
          f"frame; zaz' = K-step latent rollout (its VAE reconstruction: {vae:.3f}). "
          "sas'/zaz' are driven by the true actions, which are a function of the true state.")
    if args.csv:
        with open(args.csv, "w") as f:
            f.write("model,recon_rms,open_loop_k1,open_loop_k5,open_loop_k10\n")
            for r in rows:
                f.write(",".join([r[0]] + [f"{v:.4f}" for v in r[1:]]) + "\n")


if __name__ == "__main__":
    main()
