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
from typing import Any

from dishctl._base import identity_dump
from dishctl.config import RunConfig
from dishctl.configio import override
from dishctl.errors import ArtifactError, ConfigError
from dishctl.store import Artifact, ArtifactKey, ArtifactStore, StageWriter
from stages._common import Ctx, Need, Option, Opts, Prepared, Stage, StageResult, env_identity, no_progress, run_stage
from stages._inputs import (
    check_model_features,
    env_config,
    load_internal_model,
    model_file,
    policy_act,
    policy_need,
    policy_ref,
)


def _iterations(cfg: RunConfig, iteration: int) -> list[int]:
    """The iterations whose (policy, models) are rows: `evaluate.iterations`, default 1..l."""
    ec = cfg.evaluate
    its = sorted(set(ec.iterations)) if ec.iterations else list(range(1, iteration + 1))
    if its[0] < 1 or its[-1] > iteration:
        raise ConfigError(f"evaluate.iterations {ec.iterations}: must lie in 1..{iteration} (evaluate --iter {iteration})")
    return its


def _inputs(cfg: RunConfig, iteration: int, opts: Opts) -> list[Need]:
    """Per row iteration i: its policy (--policy replaces iteration l's only; only l's is required)
    and every model of `evaluate.models` that has an artifact (the others are skipped, listed)."""
    needs = []
    for it in _iterations(cfg, iteration):
        need = policy_need(cfg.run, it, opts["policy"] if it == iteration else None, optional=it != iteration)
        if need is not None:
            needs.append(need)
        needs += [Need(f"{kind}@{it}", ArtifactKey(cfg.run, it, "fit-latent", kind), "fit-latent", optional=True)
                  for kind in cfg.evaluate.models]
    return needs




def _prepare(ctx: Ctx) -> Prepared:
    """Everything that can be wrong with the inputs fails here, before any simulation."""
    from dishctl.planning.evaluate import row_label

    cfg, l, policy = ctx.cfg, ctx.iteration, ctx.opts["policy"]
    ec = override(cfg.evaluate, {"seed": ctx.seed, "planner.device": ctx.device}, "evaluate")
    its = _iterations(cfg, l)
    models, policies, files, refs, skipped, inputs = {}, {}, {}, {}, {}, []
    for it in its:
        p_art = ctx.found.get(f"policy@{it}")
        if p_art is None and (it != l or policy is None):
            skipped.update({row_label(k, it): f"no artifact {ArtifactKey(cfg.run, it, 'imitate').id}" for k in ec.models})
            continue
        ref = policy_ref(policy if it == l else None, p_art)
        act = policy_act(policy if it == l else None, p_art)
        found = []
        for kind in ec.models:
            art = ctx.found.get(f"{kind}@{it}")
            if art is None:
                skipped[row_label(kind, it)] = f"no artifact {ArtifactKey(cfg.run, it, 'fit-latent', kind).id}"
                continue
            model = check_model_features(cfg, load_internal_model(art, kind, ctx.device), f"{art.id}")
            models[(kind, it)], policies[(kind, it)] = model, act
            files[(kind, it)], refs[(kind, it)] = (str(model_file(art)), kind), ref
            found.append(art)
        if found:
            inputs += ([p_art] if p_art is not None else []) + found
    if not models:
        raise ArtifactError(f"evaluate: none of the models {ec.models} has a fit-latent artifact for "
                            f"{cfg.run}/iter-{its} ({'; '.join(skipped.values())})")
    ctx.state.update(evaluate=ec, models=models, policies=policies, model_files=files, policy_refs=refs, skipped=skipped)
    return Prepared({"evaluate": identity_dump(ec),
                     "env": env_identity(cfg),
                     "policy": policy, "iterations": its}, inputs)


def _reused(ctx: Ctx, art: Artifact) -> list[Any]:
    m = json.loads(art.file("metrics.json").read_text())
    return list(comp_tables(m["comp1"], m["comp2"]))


def _body(ctx: Ctx, w: StageWriter) -> list[Any]:
    from dishctl.planning.evaluate import (
        EXTRA_METRICS,
        METRICS,
        TRUE_PATH_METRICS,
        humanoid_following_workers,
        row_label,
        write_report,
    )
    from dishctl.planning.workers import HumanoidSetup

    ec, skipped = ctx.state["evaluate"], ctx.state["skipped"]
    # each worker (or this process, with evaluate.workers = 1) builds the env, policies and models from their files
    setup = HumanoidSetup(env_config(ctx.cfg, ec.episode_s + ec.lead_in_s).model_dump(mode="json"),
                          ctx.state["model_files"], ctx.state["policy_refs"], ctx.device)
    report = humanoid_following_workers(setup, ec, progress=lambda d, t, desc: ctx.progress(d, t, "evaluate", episode=desc))
    report.skipped.update(skipped)
    write_report(report, w.dir, plots=ec.plots)
    w.metrics.update(
        comp1={row_label(r["model"], r["iteration"]):
               {m: (None if (m in TRUE_PATH_METRICS and r["fell"]) else r[m]) for m in METRICS + EXTRA_METRICS}
               | {"falls": r["falls"], "episodes": r["episodes"]}
               | {f"paper_{m}": r[f"paper_{m}"] for m in METRICS if r["in_paper"]} for r in report.comp1()},
        skipped=skipped,
    )
    t1, t2 = comp_tables(report.comp1(), report.comp2())
    lines: list[Any] = [t1, t2] + [f"skipped {k}: {v}" for k, v in skipped.items()]
    lines.append(f"tables: {w.final / 'comp1.csv'}, {w.final / 'comp2.csv'}")
    return lines


def comp_tables(comp1: list[dict], comp2: list[dict]):
    """Rich tables of Comp1 (averaged over tasks) and Comp2 (per task)."""
    from rich.table import Table

    from dishctl.planning.evaluate import EXTRA_METRICS, METRICS, fmt_cell

    def paper(r: dict, metrics) -> list[str]:
        return ["F" if r.get(f"paper_{m}") is None else f"{r[f'paper_{m}']:.4f}" for m in metrics]

    t1 = Table(title="Table Comp1: trajectory following, RMS in metres (mean ± std over episodes; F = fell), "
                     "each row above the paper's value")
    t1.add_column("model", no_wrap=True)
    t1.add_column("L", justify="right", no_wrap=True, min_width=1)
    # EXTRA_METRICS: ours only, no paper value
    extra = ("ref-true cross-track", "speed / clip's", "plan-ref, executed segment", "plan-true, executed segment")
    for m in ("recon", "||ref-true||", "||plan-ref||", "||plan-true||", "falls", *extra):
        t1.add_column(m, justify="right", no_wrap=True)
    for r in comp1:
        it = r.get("iteration", 1)
        t1.add_row(r["model"], str(it), *[fmt_cell(r, m) for m in METRICS], f"{r['falls']}/{r['episodes']}",
                   *[fmt_cell(r, m) for m in EXTRA_METRICS])
        if r.get("in_paper"):
            t1.add_row("[dim]  paper[/dim]", "", *[f"[dim]{v}[/dim]" for v in paper(r, METRICS)], "", *[""] * len(extra))
    t2 = Table(title="Table Comp2: per task (paper's value below each row)")
    for c in ("model", "L", "task", "||ref-true||", "||plan-ref||", "||plan-true||", "falls", *extra):
        t2.add_column(c, justify="left" if c in ("model", "task") else "right", no_wrap=True, min_width=1)
    for r in comp2:
        t2.add_row(r["model"], str(r.get("iteration", 1)), r["task"], *[fmt_cell(r, m) for m in METRICS[1:]],
                   f"{r['falls']}/{r['episodes']}", *[fmt_cell(r, m) for m in EXTRA_METRICS])
        if r.get("in_paper"):
            t2.add_row("[dim]  paper[/dim]", "", "", *[f"[dim]{v}[/dim]" for v in paper(r, METRICS[1:])], "", *[""] * len(extra))
    return t1, t2


STAGE = Stage(
    name="evaluate", section="evaluate",
    summary="Trajectory following with the hierarchical controller: Table Comp1 / Comp2 for every model.",
    key=lambda cfg, l, o: ArtifactKey(cfg.run, l, "evaluate"),
    inputs=_inputs, prepare=_prepare, body=_body, reused=_reused, seed_name=lambda o: "evaluate",
    options=(Option("policy", "--policy", help="Policy of iteration l: an imitate artifact id or deepmimic:<name>."),),
    pipeline=lambda cfg, L: [(L, {})] if cfg.pipeline.evaluate else [],
)


def run(cfg: RunConfig, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        **opts: Any) -> StageResult:
    return run_stage(STAGE, cfg, store, iteration=iteration, force=force, progress=progress, **opts)
