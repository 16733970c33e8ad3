"""`dishctl fit-latent`: fit the internal model (APIAE latent SDE, or a baseline sas/shs/zaz) on the
rollouts of an iteration (paper Sec. 3.2, App. "Training internal models").

Reads: <run>/iter-<l>/collect-rollouts (or the artifact given by --rollouts).
Writes: <run>/iter-<l>/fit-latent-<model>/ with model.pt (tensor-only, `dishctl.latent.io`),
train_state.pt (resumable optimiser state), curve.csv / curve.png, latent.png, rollouts.png and
MODEL_CARD.md (what the model is, what it was fitted on, how well it does).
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
        (w.dir / "MODEL_CARD.md").write_text(_model_card(key.id, roll, ws, fc, res))
        w.extra.update({"rollouts": roll.id, "policy": roll.manifest.get("extra", {}).get("policy"),
                        "feature_set": ws.meta.feature_set, "held_out_episodes": sorted(set(held.episode.tolist()))})
    m = res.metrics
    lines = [f"model: {w.artifact.path / MODEL_FILE}",
             f"held-out recon RMS {m['held_recon_rms']:.3f} (fraction of feature std), "
             f"{m['held_recon_rms_raw']:.4f} raw; median {m['windows_per_s_median']:.0f} windows/s"]
    if "held_elbo" in m:
        lines.append(f"held-out ELBO {m['held_elbo']:.2f} nats/window (first pass {m['held_elbo_first_pass']:.2f})")
    return StageResult(w.artifact, summary={"lines": lines})


def _model_card(aid: str, roll: Any, ws: Any, fc: Any, res: Any) -> str:
    m = res.metrics
    lines = [
        f"# internal model: {aid}",
        "",
        f"Kind `{fc.model}` ({'APIAE latent SDE, n_z = %d' % fc.apiae.n_z if fc.model == 'dish' else 'ablation baseline'}), "
        f"fitted by `dishctl fit-latent --model {fc.model}` on the rollouts `{roll.id}` "
        f"(policy: {roll.manifest.get('extra', {}).get('policy')}).",
        "",
        f"- data: feature set `{ws.meta.feature_set}` (n_x = {ws.meta.n_x}), {m['train_windows']} training / "
        f"{m['held_windows']} held-out windows of K = {ws.K} steps at dt = {ws.dt} s (held-out = whole episodes)",
        f"- training: {m['epochs']} epochs (stopped by {m['stopped']}), batch {fc.batch_size}, Adam lr {fc.lr}, "
        f"median {m['windows_per_s_median']:.0f} windows/s",
        f"- held-out reconstruction RMS: {m['held_recon_rms']:.4f} of the feature std ({m['held_recon_rms_raw']:.4f} raw)",
    ]
    if "held_elbo" in m:
        lines.append(f"- held-out ELBO: {m['held_elbo']:.2f} nats/window after R = {fc.apiae.R} passes "
                     f"({m['held_elbo_first_pass']:.2f} after the first)")
    lines += [
        "- files: model.pt (tensor-only; `dishctl.latent.io.load_model`), curve.csv/.png (training curve), "
        "latent.png (held-out latent states coloured by measured yaw rate), rollouts.png (open-loop root paths "
        "coloured by h), train_state.pt (resume state)",
        "",
    ]
    return "\n".join(lines)
