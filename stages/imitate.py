"""`dishctl imitate`: train pi(a|s,h) with multi-task PPO (paper Sec. 3.3) into an artifact.

Reads: iteration 1: optionally the imitate artifact named by --init (or 'deepmimic:<name>').
       iteration l >= 2: <run>/iter-<l-1>/imitate (the warm start, unless --init names another) and
       <run>/iter-<l-1>/fit-latent-<command_planner.model> (the internal model whose planner commands
       h inside every sampling worker, following each task's reference root path; paper Alg. 2).
Writes: <run>/iter-<l>/imitate/ with latest.pt (checkpoint), ckpt_*.pt, train_log.csv.
An interrupted run keeps its partial folder; rerunning resumes from its last checkpoint.
"""

from __future__ import annotations

import math
import shutil
from typing import Any

from dishctl._base import identity_dump
from dishctl.config import RunConfig
from dishctl.configio import override
from dishctl.registry import is_deepmimic
from dishctl.rl.config import ImitateConfig
from dishctl.store import Artifact, ArtifactKey, ArtifactStore, StageWriter
from stages._common import (
    Ctx,
    Need,
    Option,
    Opts,
    Prepared,
    Stage,
    StageResult,
    env_identity,
    no_progress,
    run_stage,
    tensorboard_scalars,
)
from stages._inputs import CHECKPOINT_FILE, check_model_features, load_internal_model, model_file


def _tb_groups() -> list[tuple[str, tuple[str, ...]]]:
    """TensorBoard tags of train_log.csv's columns, at step = samples: losses/, perf/, eval/,
    schedule/, and charts/ for the rest (returns, episode lengths, falls, reward per step)."""
    from dishctl.rl.train import TIMING_COLUMNS

    return [("losses", ("actor_loss", "critic_loss", "approx_kl", "clip_frac", "bound_loss", "adv_std",
                        "value_mean", "target_mean")),
            ("perf", TIMING_COLUMNS), ("eval", ("eval_",)), ("schedule", ("exp_", "actor_lr", "actor_trained"))]


def _init(cfg: RunConfig, iteration: int, opts: Opts) -> str | None:
    """The warm start: --init, else imitate.init at l = 1 and the policy of iteration l-1 from l = 2."""
    if opts["init"] is not None:
        return str(opts["init"])
    return cfg.imitate.init if iteration == 1 else ArtifactKey(cfg.run, iteration - 1, "imitate").id


def _inputs(cfg: RunConfig, iteration: int, opts: Opts) -> list[Need]:
    init = _init(cfg, iteration, opts)
    needs = [] if init is None or is_deepmimic(init) else [Need("init", init, "imitate")]
    if iteration >= 2:
        needs.append(Need("planner_model", ArtifactKey(cfg.run, iteration - 1, "fit-latent", cfg.command_planner.model),
                          "fit-latent"))
    return needs


def _imitate_config(ctx: Ctx) -> ImitateConfig:
    device = ctx.cfg.device
    return override(ctx.cfg.imitate, {
        "iteration": ctx.iteration, "seed": ctx.seed,
        "sampler.backend": ctx.opts["backend"], "sampler.ray_address": ctx.opts["ray_address"],
        # 'auto' leaves the learner's own device setting
        "ppo.device": device if device != "auto" else None,
    }, "imitate")




def _prepare(ctx: Ctx) -> Prepared:
    ic = _imitate_config(ctx)
    ctx.state["imitate"] = ic
    init = _init(ctx.cfg, ctx.iteration, ctx.opts)
    # total_samples and max_wall_s are EXECUTION fields: asking for more continues the same run
    config: dict[str, Any] = {"imitate": identity_dump(ic),
                              "env": env_identity(ctx.cfg), "init": init}
    m_art = ctx.found.get("planner_model")
    if m_art is not None:
        from dishctl.planning.commander import CommandPlannerSpec

        cp = ctx.cfg.command_planner
        # a wrong or corrupt model, or one reading other features than the env gives, fails here, not in a worker
        check_model_features(ctx.cfg, load_internal_model(m_art, cp.model, "cpu"), m_art.id)
        ctx.state["planner"] = CommandPlannerSpec.from_file(model_file(m_art), cp, source=m_art.id)
        config["command_planner"] = identity_dump(cp)
    return Prepared(config, [a for a in ctx.found.values() if a is not None])


def _finished(ctx: Ctx, art: Artifact) -> bool:
    return int(art.metrics.get("samples", 0)) >= ctx.state["imitate"].total_samples


def _replace_reason(ctx: Ctx, art: Artifact) -> str:
    have, want = int(art.metrics.get("samples", 0)), ctx.state["imitate"].total_samples
    if ctx.opts["resume"] is not False:
        return f"it is extended from {have} to {want} samples"
    return f"it is trained again from scratch for {want} samples (--no-resume)"


def _body(ctx: Ctx, w: StageWriter) -> list[Any]:
    from dishctl.rl.train import train

    ic: ImitateConfig = ctx.state["imitate"]
    planner = ctx.state.get("planner")
    resume = ctx.opts["resume"] is not False
    if ctx.previous is not None and resume and not (w.dir / CHECKPOINT_FILE).is_file():
        for name in ctx.previous.manifest.get("files", {}):  # extend the finished run from its last checkpoint
            (w.dir / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ctx.previous.path / name, w.dir / name)
    init_art = ctx.found.get("init")
    init = str(init_art.file(CHECKPOINT_FILE)) if init_art is not None else _init(ctx.cfg, ctx.iteration, ctx.opts)
    with tensorboard_scalars(w, ctx.progress, "samples", _tb_groups()) as scalars:
        res = train(ic, w.dir, init=init, resume=resume, progress=ctx.progress, env_config=ctx.cfg.env,
                    command_planner=planner, scalars=scalars)
    row = res.last_row
    w.metrics.update(
        iterations=res.iteration, samples=res.samples, wall_s=round(res.wall_s, 1), worker_restarts=res.restarts,
        **{k: row[k] for k in row if k.startswith(("return_t", "ep_len_s_t", "reward_per_step"))
           and isinstance(row[k], float) and math.isfinite(row[k])},
    )
    if planner is not None:
        cp = ctx.cfg.command_planner
        w.metrics["plan_share_of_sampling"] = round(float(row.get("plan_s", 0.0)) / max(float(row.get("sample_s", 1.0)), 1e-9), 4)
        w.extra["commands"] = {"source": "planner", "internal_model": planner.source,
                               "warm_start": _init(ctx.cfg, ctx.iteration, ctx.opts),
                               "particles": cp.planner.n_particles, "horizon": cp.planner.horizon,
                               "replan_hz": cp.replan_hz}
    else:
        w.extra["commands"] = {"source": "w^T onehot(task)", "command_weights": list(ic.command_weights)}
    _finish_folder(w, init, w.extra["commands"])
    return [f"log: {w.final / 'train_log.csv'}", f"card: {w.final / 'MODEL_CARD.md'}"]


def _finish_folder(w: StageWriter, init: str | None, commands: dict[str, Any]) -> None:
    """The artifact keeps latest.pt (all a resume or a warm start reads) and gains its model card;
    the numbered checkpoints, a safety net while training, would only multiply its size."""
    from dishctl.rl.card import model_card
    from dishctl.store import invocation

    for old in w.dir.glob("ckpt_*.pt"):
        old.unlink()
    card = model_card(w.dir, w.key.id, f"`{invocation()}`",
                      init=init, commands=commands)
    (w.dir / "MODEL_CARD.md").write_text(card)


STAGE = Stage(
    name="imitate", section="imitate",
    summary="Train the command-conditioned low-level policy pi(a|s,h) with multi-task PPO (paper Sec. 3.3).",
    key=lambda cfg, l, o: ArtifactKey(cfg.run, l, "imitate"),
    inputs=_inputs, prepare=_prepare, body=_body, finished=_finished, replace_reason=_replace_reason,
    options=(
        Option("init", "--init", help="Warm start: deepmimic:<name> or an imitate artifact id."),
        Option("resume", "--resume", True, "Continue an interrupted run from its last checkpoint.", bool, "--no-resume"),
        Option("backend", "--backend", help="Sampling backend: local or ray."),
        Option("ray_address", "--ray-address", help="Ray cluster address (with --backend ray)."),
    ),
)


def run(cfg: RunConfig, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        **opts: Any) -> StageResult:
    return run_stage(STAGE, cfg, store, iteration=iteration, force=force, progress=progress, **opts)
