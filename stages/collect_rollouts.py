"""`dishctl collect-rollouts`: run the low-level policy under random commands h (paper Sec. 3.4) and
write the rollout HDF5 the internal model trains on.

Reads: <run>/iter-<l>/imitate (its latest.pt), another imitate artifact id, or 'deepmimic:<name>'.
Writes: <run>/iter-<l>/collect-rollouts/rollouts.h5 (layout: `dishctl.latent.rollouts`).
"""

from __future__ import annotations

from typing import Any

from dishctl._base import identity_dump
from dishctl.config import RunConfig
from dishctl.configio import override
from dishctl.errors import DataError
from dishctl.store import ArtifactKey, ArtifactStore, StageWriter
from stages._common import Ctx, Need, Option, Opts, Prepared, Stage, StageResult, env_identity, no_progress, run_stage
from stages._inputs import CHECKPOINT_FILE, ROLLOUTS_FILE, policy_need


def _inputs(cfg: RunConfig, iteration: int, opts: Opts) -> list[Need]:
    need = policy_need(cfg.run, iteration, opts["policy"])
    return [need] if need is not None else []


def _prepare(ctx: Ctx) -> Prepared:
    cc = override(ctx.cfg.collect, {"seed": ctx.seed}, "collect")
    ctx.state["collect"] = cc
    inputs = [a for a in ctx.found.values() if a is not None]
    policy = ctx.opts["policy"]
    return Prepared({"collect": identity_dump(cc), "env": env_identity(ctx.cfg),
                     "policy": policy if not inputs else "imitate"}, inputs)


def _body(ctx: Ctx, w: StageWriter) -> list[Any]:
    from dishctl.latent.collect import PolicySpec, collect

    cc = ctx.state["collect"]
    inputs = w.inputs
    spec = (PolicySpec("checkpoint", str(inputs[0].file(CHECKPOINT_FILE))) if inputs
            else PolicySpec("deepmimic", ctx.opts["policy"]))
    summary = collect(w.dir / ROLLOUTS_FILE, cc, spec, env_config=ctx.cfg.env, progress=ctx.progress)
    if summary["n_windows"] == 0:  # nothing a model could train on: never finish (or replace) with it
        raise DataError(f"collect-rollouts: {summary['n_episodes']} episodes gave 0 windows of K = {cc.K} model "
                        f"steps (collect.episode_seconds = {cc.episode_seconds} s, {summary['n_fell']} fell); "
                        "nothing was written")
    w.metrics.update({k: (round(v, 2) if isinstance(v, float) else v) for k, v in summary.items()})
    w.extra["policy"] = spec.to_dict() if not inputs else {"artifact": inputs[0].id}
    return [f"rollouts: {w.final / ROLLOUTS_FILE}",
            f"{summary['n_episodes']} episodes, {summary['n_steps']} steps, {summary['n_windows']} windows, "
            f"{summary['n_fell']} fell"]


STAGE = Stage(
    name="collect-rollouts", section="collect",
    summary="Run the low-level policy under random commands h and write the rollout HDF5 the model trains on.",
    key=lambda cfg, l, o: ArtifactKey(cfg.run, l, "collect-rollouts"),
    inputs=_inputs, prepare=_prepare, body=_body, seed_name=lambda o: "collect-rollouts",
    options=(Option("policy", "--policy", help="Imitate artifact id or deepmimic:<name> (default: this run's iteration)."),),
)


def run(cfg: RunConfig, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        **opts: Any) -> StageResult:
    return run_stage(STAGE, cfg, store, iteration=iteration, force=force, progress=progress, **opts)
