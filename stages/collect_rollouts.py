"""`dishctl collect-rollouts`: run the low-level policy under random commands h (paper Sec. 3.4) and
write the rollout HDF5 the internal model trains on.

Reads: <run>/iter-<l>/imitate (its latest.pt), another imitate artifact id, or 'deepmimic:<name>'.
Writes: <run>/iter-<l>/collect-rollouts/rollouts.h5 (layout: `dishctl.latent.rollouts`).
"""

from __future__ import annotations

from typing import Any

from dishctl.errors import DataError
from dishctl.latent.collect import PolicySpec, collect
from dishctl.store import ArtifactKey, ArtifactStore
from stages._common import StageResult, no_progress, reuse_or_none

ROLLOUTS_FILE = "rollouts.h5"


def _seed(cfg: Any, stage: str, iteration: int) -> int:
    fn = getattr(cfg, "stage_seed", None)
    return fn(stage, iteration) if callable(fn) else int(getattr(cfg, "seed", 0))


def run(cfg: Any, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        policy: str | None = None) -> StageResult:
    cc = cfg.collect.model_copy(update={"seed": _seed(cfg, "collect-rollouts", iteration)})
    key = ArtifactKey(run=cfg.run, iteration=iteration, stage="collect-rollouts")
    if policy is not None and policy.startswith("deepmimic:"):
        spec, inputs = PolicySpec("deepmimic", policy), []
    else:
        art = store.get(policy or ArtifactKey(cfg.run, iteration, "imitate"), stage="imitate")
        spec, inputs = PolicySpec("checkpoint", str(art.file("latest.pt"))), [art]
    stage_cfg = {"collect": cc.model_dump(mode="json"), "env": cfg.env.model_dump(mode="json"),
                 "policy": policy if policy is not None and policy.startswith("deepmimic:") else "imitate"}
    done = reuse_or_none(store, key, stage_cfg, inputs, force)
    if done is not None:
        return done
    with store.writer(key, stage_cfg, inputs, seed=cc.seed, force=force) as w:
        summary = collect(w.dir / ROLLOUTS_FILE, cc, spec, env_config=cfg.env, progress=progress)
        if summary["n_windows"] == 0:  # nothing a model could train on: never finish (or replace) with it
            raise DataError(f"collect-rollouts: {summary['n_episodes']} episodes gave 0 windows of K = {cc.K} model "
                            f"steps (collect.episode_seconds = {cc.episode_seconds} s, {summary['n_fell']} fell); "
                            "nothing was written")
        w.metrics.update({k: (round(v, 2) if isinstance(v, float) else v) for k, v in summary.items()})
        w.extra["policy"] = spec.to_dict() if not inputs else {"artifact": inputs[0].id}
    lines = [f"rollouts: {w.artifact.path / ROLLOUTS_FILE}",
             f"{summary['n_episodes']} episodes, {summary['n_steps']} steps, {summary['n_windows']} windows, "
             f"{summary['n_fell']} fell"]
    return StageResult(w.artifact, summary={"lines": lines})
