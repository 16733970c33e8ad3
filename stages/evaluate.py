"""`dishctl evaluate`: trajectory following with the hierarchical controller (Table Comp1 / Comp2).

Reads: for every iteration i of `evaluate.iterations` (default 1..l): <run>/iter-<i>/imitate (the
low-level policy pi(a|s,h) of that iteration) and <run>/iter-<i>/fit-latent-<m> for every model m
of `evaluate.models` that exists (the others are skipped and listed). Each (model, iteration) is a
row, driving its own iteration's policy: DISH (i = 1) and DISH+ (i = 2) side by side, next to the
paper's values.
Writes: <run>/iter-<l>/evaluate/ with comp1.csv, comp2.csv, episodes.csv, metrics.json and
paths_<model>_iter<i>_<task>.png; the manifest metrics hold Table Comp1 keyed '<model>/iter-<i>'.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from dishctl.errors import ArtifactError, ConfigError
from dishctl.planning.config import EvaluateConfig
from dishctl.planning.evaluate import METRICS, fmt_cell, humanoid_following, row_label, write_report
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

    def paper(r: dict, metrics) -> list[str]:
        return ["F" if r.get(f"paper_{m}") is None else f"{r[f'paper_{m}']:.4f}" for m in metrics]

    t1 = Table(title="Table Comp1: trajectory following, RMS in metres (mean ± std over episodes; F = fell), "
                     "each row above the paper's value")
    t1.add_column("model", no_wrap=True)
    t1.add_column("L", justify="right", no_wrap=True, min_width=1)
    for m in ("recon", "||ref-true||", "||plan-ref||", "||plan-true||", "falls"):
        t1.add_column(m, justify="right", no_wrap=True)
    for r in comp1:
        it = r.get("iteration", 1)
        t1.add_row(r["model"], str(it), *[fmt_cell(r, m) for m in METRICS], f"{r['falls']}/{r['episodes']}")
        if r.get("in_paper"):
            t1.add_row("[dim]  paper[/dim]", "", *[f"[dim]{v}[/dim]" for v in paper(r, METRICS)], "")
    t2 = Table(title="Table Comp2: per task (paper's value below each row)")
    for c in ("model", "L", "task", "||ref-true||", "||plan-ref||", "||plan-true||", "falls"):
        t2.add_column(c, justify="left" if c in ("model", "task") else "right", no_wrap=True, min_width=1)
    for r in comp2:
        t2.add_row(r["model"], str(r.get("iteration", 1)), r["task"], *[fmt_cell(r, m) for m in METRICS[1:]],
                   f"{r['falls']}/{r['episodes']}")
        if r.get("in_paper"):
            t2.add_row("[dim]  paper[/dim]", "", "", *[f"[dim]{v}[/dim]" for v in paper(r, METRICS[1:])], "")
    return t1, t2


def run(cfg: Any, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        policy: str | None = None) -> StageResult:
    device = cfg.torch_device() if hasattr(cfg, "torch_device") else "cpu"
    ec: EvaluateConfig = cfg.evaluate
    seed = cfg.stage_seed("evaluate", iteration) if hasattr(cfg, "stage_seed") else ec.seed
    ec = ec.model_copy(update={"seed": seed, "planner": ec.planner.model_copy(update={"device": device})})

    its = sorted(set(ec.iterations)) if ec.iterations else list(range(1, iteration + 1))
    if its[0] < 1 or its[-1] > iteration:
        raise ConfigError(f"evaluate.iterations {ec.iterations}: must lie in 1..{iteration} (evaluate --iter {iteration})")
    # everything that can be wrong with the inputs fails here, before any simulation
    models, policies, skipped, inputs = {}, {}, {}, []
    for it in its:
        try:  # --policy replaces this iteration's policy only
            act, p_inputs = resolve_policy(store, cfg.run, it, policy if it == iteration else None)
        except ArtifactError:
            if it == iteration:
                raise
            skipped.update({row_label(k, it): f"no artifact {ArtifactKey(cfg.run, it, 'imitate').id}" for k in ec.models})
            continue
        found = []
        for kind in ec.models:
            art = store.find(ArtifactKey(cfg.run, it, "fit-latent", kind))
            if art is None:
                skipped[row_label(kind, it)] = f"no artifact {ArtifactKey(cfg.run, it, 'fit-latent', kind).id}"
                continue
            models[(kind, it)], policies[(kind, it)] = load_internal_model(art, kind, device), act
            found.append(art)
        if found:
            inputs += p_inputs + found
    if not models:
        raise ArtifactError(f"evaluate: none of the models {ec.models} has a fit-latent artifact for "
                            f"{cfg.run}/iter-{its} ({'; '.join(skipped.values())})")

    key = ArtifactKey(cfg.run, iteration, "evaluate")
    stage_cfg = {"evaluate": ec.model_dump(mode="json"), "env": cfg.env.model_dump(mode="json"), "policy": policy,
                 "iterations": its}
    done = reuse_or_none(store, key, stage_cfg, inputs, force)
    if done is not None:
        m = json.loads(done.artifact.file("metrics.json").read_text())
        done.summary = {"lines": list(comp_tables(m["comp1"], m["comp2"]))}
        return done
    torch.set_num_threads(ec.num_threads)
    with store.writer(key, stage_cfg, inputs, seed=seed, force=force) as w:
        env, _ = make_env(cfg, ec.episode_s)
        try:
            report = humanoid_following(models, env, policies, ec,
                                        progress=lambda d, t, desc: progress(d, t, "evaluate", episode=desc))
        finally:
            env.close()
        report.skipped.update(skipped)
        write_report(report, w.dir, plots=ec.plots)
        w.metrics.update(
            comp1={row_label(r["model"], r["iteration"]):
                   {m: (None if (m in ("ref_true", "plan_true") and r["fell"]) else r[m]) for m in METRICS}
                   | {"falls": r["falls"], "episodes": r["episodes"]}
                   | {f"paper_{m}": r[f"paper_{m}"] for m in METRICS if r["in_paper"]} for r in report.comp1()},
            skipped=skipped,
        )
    t1, t2 = comp_tables(report.comp1(), report.comp2())
    lines: list[Any] = [t1, t2] + [f"skipped {k}: {v}" for k, v in skipped.items()]
    lines.append(f"tables: {w.artifact.path / 'comp1.csv'}, {w.artifact.path / 'comp2.csv'}")
    return StageResult(w.artifact, summary={"lines": lines})
