"""`dishctl evaluate`: trajectory following with the hierarchical controller (Table Comp1 / Comp2).

Reads: <run>/iter-<l>/imitate (the low-level policy pi(a|s,h)), and <run>/iter-<l>/fit-latent-<m>
for every model m of `evaluate.models` that exists (the others are skipped and listed).
Writes: <run>/iter-<l>/evaluate/ with comp1.csv, comp2.csv, episodes.csv, metrics.json and
paths_<model>_<task>.png; the manifest metrics hold Table Comp1.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from dishctl.errors import ArtifactError
from dishctl.planning.config import EvaluateConfig
from dishctl.planning.evaluate import METRICS, fmt_cell, humanoid_following, write_report
from dishctl.store import Artifact, ArtifactKey, ArtifactStore
from stages._common import StageResult, no_progress, reuse_or_none

MODEL_FILE = "model.pt"


def model_file(art: Artifact) -> Path:
    """The internal-model file of a fit-latent artifact ('model.pt', else its only *.pt that is
    not a training checkpoint)."""
    files = list(art.manifest.get("files", {}))
    if MODEL_FILE in files:
        return art.file(MODEL_FILE)
    cands = [f for f in files if f.endswith(".pt") and not any(w in f for w in ("ckpt", "checkpoint", "state", "partial"))]
    if len(cands) == 1:
        return art.file(cands[0])
    raise ArtifactError(f"artifact {art.id}: no internal-model file ({MODEL_FILE}) among {sorted(files)}")


def load_internal_model(art: Artifact, kind: str, device: str):
    """Load the model of a fit-latent artifact, insisting on its kind (ArtifactError otherwise)."""
    from dishctl.latent.io import load_model

    if art.stage != "fit-latent":
        raise ArtifactError(f"artifact {art.id} is a {art.stage!r} artifact, expected 'fit-latent'")
    return load_model(model_file(art), expect_kind=kind).to(device).eval()


def resolve_policy(store: ArtifactStore, run: str, iteration: int, policy: str | None):
    """(policy function, input artifacts): the run's imitate artifact of this iteration, another
    imitate artifact id, or 'deepmimic:<name>' (a DeepMimic policy, which ignores h)."""
    if policy is not None and policy.startswith("deepmimic:"):
        from dishctl.rl.playback import load_policy

        return load_policy(policy), []
    from dishctl.rl.checkpoint import load_policy

    art = store.get(policy or ArtifactKey(run, iteration, "imitate"), stage="imitate")
    return load_policy(art.file("latest.pt")).act, [art]


def make_env(cfg: Any, seconds: float):
    from dishctl.rl.playback import c_stdout_to_stderr
    from dishctl.sim.config import EnvConfig
    from dishctl.sim.env import HumanoidImitationEnv

    env_cfg = cfg.env if getattr(cfg, "env", None) is not None else EnvConfig()
    env_cfg = env_cfg.model_copy(update={"episode_seconds": max(float(env_cfg.episode_seconds), seconds + 1.0)})
    with c_stdout_to_stderr():
        return HumanoidImitationEnv(env_cfg), env_cfg


def comp_tables(comp1: list[dict], comp2: list[dict]):
    """Rich tables of Comp1 (averaged over tasks) and Comp2 (per task)."""
    from rich.table import Table

    t1 = Table(title="Table Comp1: trajectory following, RMS in metres (mean ± std over episodes; F = fell)")
    t1.add_column("model", no_wrap=True)
    for m in ("recon", "||ref-true||", "||plan-ref||", "||plan-true||", "falls"):
        t1.add_column(m, justify="right", no_wrap=True)
    for r in comp1:
        t1.add_row(r["model"], *[fmt_cell(r, m) for m in METRICS], f"{r['falls']}/{r['episodes']}")
    t2 = Table(title="Table Comp2: per task")
    for c in ("model", "task", "||ref-true||", "||plan-ref||", "||plan-true||", "falls"):
        t2.add_column(c, justify="left" if c in ("model", "task") else "right", no_wrap=True)
    for r in comp2:
        t2.add_row(r["model"], r["task"], *[fmt_cell(r, m) for m in METRICS[1:]], f"{r['falls']}/{r['episodes']}")
    return t1, t2


def run(cfg: Any, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        policy: str | None = None) -> StageResult:
    device = cfg.torch_device() if hasattr(cfg, "torch_device") else "cpu"
    ec: EvaluateConfig = cfg.evaluate
    seed = cfg.stage_seed("evaluate", iteration) if hasattr(cfg, "stage_seed") else ec.seed
    ec = ec.model_copy(update={"seed": seed, "planner": ec.planner.model_copy(update={"device": device})})

    # everything that can be wrong with the inputs fails here, before any simulation
    act, inputs = resolve_policy(store, cfg.run, iteration, policy)
    models, skipped = {}, {}
    for kind in ec.models:
        art = store.find(ArtifactKey(cfg.run, iteration, "fit-latent", kind))
        if art is None:
            skipped[kind] = f"no artifact {ArtifactKey(cfg.run, iteration, 'fit-latent', kind).id}"
            continue
        models[kind] = load_internal_model(art, kind, device)
        inputs.append(art)
    if not models:
        raise ArtifactError(f"evaluate: none of the models {ec.models} has a fit-latent artifact for "
                            f"{cfg.run}/iter-{iteration} ({'; '.join(skipped.values())})")

    key = ArtifactKey(cfg.run, iteration, "evaluate")
    stage_cfg = {"evaluate": ec.model_dump(mode="json"), "env": cfg.env.model_dump(mode="json"), "policy": policy}
    done = reuse_or_none(store, key, stage_cfg, inputs, force)
    if done is not None:
        m = json.loads(done.artifact.file("metrics.json").read_text())
        done.summary = {"lines": list(comp_tables(m["comp1"], m["comp2"]))}
        return done
    torch.set_num_threads(ec.num_threads)
    with store.writer(key, stage_cfg, inputs, seed=seed, force=force) as w:
        env, _ = make_env(cfg, ec.episode_s)
        try:
            report = humanoid_following(models, env, act, ec,
                                        progress=lambda d, t, desc: progress(d, t, "evaluate", episode=desc))
        finally:
            env.close()
        report.skipped.update(skipped)
        write_report(report, w.dir, plots=ec.plots)
        w.metrics.update(
            comp1={r["model"]: {m: (None if (m in ("ref_true", "plan_true") and r["fell"]) else r[m]) for m in METRICS}
                   | {"falls": r["falls"], "episodes": r["episodes"]} for r in report.comp1()},
            skipped=skipped,
        )
    t1, t2 = comp_tables(report.comp1(), report.comp2())
    lines: list[Any] = [t1, t2] + [f"skipped {k}: {v}" for k, v in skipped.items()]
    lines.append(f"tables: {w.artifact.path / 'comp1.csv'}, {w.artifact.path / 'comp2.csv'}")
    return StageResult(w.artifact, summary={"lines": lines})
