"""`dishctl fit-latent`: fit the internal model (APIAE latent SDE, or a baseline sas/shs/zaz) on the
rollouts of an iteration (paper Sec. 3.2, App. "Training internal models").

Reads: <run>/iter-<l>/collect-rollouts (or the artifact given by --rollouts).
Writes: <run>/iter-<l>/fit-latent-<model>/ with model.pt (tensor-only, `dishctl.latent.io`),
train_state.pt (resumable optimiser state), curve.csv / curve.png, latent.png, rollouts.png.
The manifest's inputs link the rollouts; `extra` names the policy the rollouts came from.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dishctl.latent.rollouts import read_windows
from dishctl.latent.train import fit, plot_curve, plot_latent, plot_rollouts, write_curve_csv
from dishctl.store import ArtifactKey, ArtifactStore
from stages._common import StageResult, no_progress, reuse_or_none

MODEL_FILE = "model.pt"


def run(cfg: Any, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        model: str = "dish", rollouts: str | None = None) -> StageResult:
    from stages.collect_rollouts import ROLLOUTS_FILE, _seed

    device = cfg.torch_device() if hasattr(cfg, "torch_device") else "cpu"
    fc = cfg.fit_latent.model_copy(update={"model": model, "seed": _seed(cfg, f"fit-latent-{model}", iteration),
                                           "device": device})
    fc = type(fc).model_validate(fc.model_dump())  # re-validate the overridden fields
    roll = store.get(rollouts or ArtifactKey(cfg.run, iteration, "collect-rollouts"), stage="collect-rollouts")
    key = ArtifactKey(run=cfg.run, iteration=iteration, stage="fit-latent", variant=model)
    stage_cfg = {"fit_latent": fc.model_dump(mode="json", exclude={"epochs", "max_seconds"})}
    stage_cfg["fit_latent"]["epochs"] = fc.epochs
    done = reuse_or_none(store, key, stage_cfg, [roll], force)
    if done is not None:
        return done
    with store.writer(key, stage_cfg, [roll], seed=fc.seed, force=force) as w:
        ws = read_windows(roll.file(ROLLOUTS_FILE), K=fc.apiae.K)
        train, held = ws.split_by_episode(fc.holdout_fraction, np.random.default_rng(fc.seed))
        if len(held) == 0:
            held = train
        res = fit(train, held, fc, progress=progress, checkpoint=w.dir / "train_state.pt")
        res.model.save(w.dir / MODEL_FILE)
        write_curve_csv(res.curve, w.dir / "curve.csv")
        plot_curve(res.curve, w.dir / "curve.png", title=f"fit-latent {model}: {roll.id}")
        plot_latent(res.model, held, w.dir / "latent.png", seed=fc.seed)
        yaw = plot_rollouts(res.model, held, w.dir / "rollouts.png", fc.plot_h, seconds=fc.plot_seconds,
                            n_starts=fc.plot_rollouts, seed=fc.seed)
        w.metrics.update(res.metrics)
        w.metrics.update(yaw)
        w.extra.update({"rollouts": roll.id, "policy": roll.manifest.get("extra", {}).get("policy"),
                        "feature_set": ws.meta.feature_set, "held_out_episodes": sorted(set(held.episode.tolist()))})
    m = res.metrics
    lines = [f"model: {w.artifact.path / MODEL_FILE}",
             f"held-out recon RMS {m['held_recon_rms']:.3f} (fraction of feature std), "
             f"{m['held_recon_rms_raw']:.4f} raw; median {m['windows_per_s_median']:.0f} windows/s"]
    if "held_elbo" in m:
        lines.append(f"held-out ELBO {m['held_elbo']:.2f} nats/window (first pass {m['held_elbo_first_pass']:.2f})")
    return StageResult(w.artifact, summary={"lines": lines})
