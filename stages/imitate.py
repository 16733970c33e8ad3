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

from dishctl.errors import ConfigError
from dishctl.planning.commander import CommandPlannerSpec
from dishctl.rl.config import ImitateConfig
from dishctl.rl.train import DEEPMIMIC_PREFIX, TIMING_COLUMNS, train
from dishctl.store import ArtifactKey, ArtifactStore
from stages._common import StageResult, no_progress, tensorboard_scalars

# TensorBoard tags of train_log.csv's columns, at step = samples: losses/, perf/, eval/, schedule/,
# and charts/ for the rest (returns, episode lengths, falls, reward per step)
TB_GROUPS = [("losses", ("actor_loss", "critic_loss", "approx_kl", "clip_frac", "bound_loss", "adv_std",
                         "value_mean", "target_mean")),
             ("perf", TIMING_COLUMNS), ("eval", ("eval_",)), ("schedule", ("exp_", "actor_lr", "actor_trained"))]


def _imitate_config(cfg: Any, iteration: int, backend: str | None, ray_address: str | None) -> ImitateConfig:
    ic = getattr(cfg, "imitate", None)
    if ic is None:
        raise ConfigError("run config: has no 'imitate' section")
    if not isinstance(ic, ImitateConfig):
        ic = ImitateConfig.model_validate(ic.model_dump() if hasattr(ic, "model_dump") else ic)
    update: dict[str, Any] = {"iteration": iteration}
    if getattr(cfg, "seed", None) is not None:
        update["seed"] = cfg.seed
    sampler = ic.sampler
    if backend is not None:
        sampler = sampler.model_copy(update={"backend": backend})
    if ray_address is not None:
        sampler = sampler.model_copy(update={"ray_address": ray_address})
    update["sampler"] = sampler
    device = getattr(cfg, "device", None)
    if device and device != "auto":
        update["ppo"] = ic.ppo.model_copy(update={"device": device})
    return ImitateConfig.model_validate({**ic.model_dump(), **{k: (v.model_dump() if hasattr(v, "model_dump") else v)
                                                               for k, v in update.items()}})


def _command_planner(cfg: Any, store: ArtifactStore, iteration: int):
    """(spec for the sampling workers, its config, the l-1 model artifact) at iteration >= 2."""
    from dishctl.planning.config import CommandPlannerConfig
    from stages.evaluate import load_internal_model, model_file

    cp = getattr(cfg, "command_planner", None) or CommandPlannerConfig()
    m_art = store.get(ArtifactKey(cfg.run, iteration - 1, "fit-latent", cp.model), stage="fit-latent")
    load_internal_model(m_art, cp.model, "cpu")  # a wrong or corrupt model fails here, not in a worker
    return CommandPlannerSpec.from_file(model_file(m_art), cp, source=m_art.id), cp, m_art


def run(cfg: Any, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        init: str | None = None, resume: bool = True, backend: str | None = None,
        ray_address: str | None = None) -> StageResult:
    ic = _imitate_config(cfg, iteration, backend, ray_address)
    env_cfg = getattr(cfg, "env", None)
    key = ArtifactKey(run=cfg.run, iteration=iteration, stage="imitate")
    inputs = []
    init_path = None
    if init is None:
        # from l = 2 on the policy of iteration l-1 is the warm start (imitate.init is iteration 1's)
        init = ic.init if iteration == 1 else ArtifactKey(cfg.run, iteration - 1, "imitate").id
    if init is not None and not init.startswith(DEEPMIMIC_PREFIX):
        art = store.get(init, stage="imitate")
        inputs.append(art)
        init_path = art.file("latest.pt")
    planner_spec, cp = None, None
    if iteration >= 2:
        planner_spec, cp, m_art = _command_planner(cfg, store, iteration)
        inputs.append(m_art)
    # total_samples and max_wall_s are left out of the identity: asking for more continues the same run
    stage_cfg = {"imitate": ic.model_dump(mode="json", exclude={"total_samples", "max_wall_s"}),
                 "env": env_cfg.model_dump(mode="json") if env_cfg is not None else None, "init": init}
    if cp is not None:
        stage_cfg["command_planner"] = cp.model_dump(mode="json")
    done = store.up_to_date(key, stage_cfg, inputs)
    have = int(done.metrics.get("samples", 0)) if done is not None else 0
    if done is not None and have >= ic.total_samples and not force:
        return StageResult(done, up_to_date=True)
    # a finished run asked for more samples is extended from its last checkpoint (with --force too: force
    # only allows the replacement); extending replaces it, which a frozen run refuses without --force
    extend = done if done is not None and have < ic.total_samples and resume else None
    why = (f"it is extended from {have} to {ic.total_samples} samples" if extend is not None else
           f"it is trained again from scratch for {ic.total_samples} samples (--no-resume)"
           if done is not None and have < ic.total_samples else None)
    with store.writer(key, stage_cfg, inputs, seed=ic.seed, force=force, replace_because=why) as w:
        if extend is not None and not (w.dir / "latest.pt").is_file():
            for name in extend.manifest.get("files", {}):
                (w.dir / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(extend.path / name, w.dir / name)
        with tensorboard_scalars(w, progress, "samples", TB_GROUPS) as scalars:
            res = train(ic, w.dir, init=init_path or init, resume=resume, progress=progress, env_config=env_cfg,
                        command_planner=planner_spec, scalars=scalars)
        row = res.last_row
        w.metrics.update(
            iterations=res.iteration, samples=res.samples, wall_s=round(res.wall_s, 1), worker_restarts=res.restarts,
            **{k: row[k] for k in row if k.startswith(("return_t", "ep_len_s_t", "reward_per_step"))
               and isinstance(row[k], float) and math.isfinite(row[k])},
        )
        if planner_spec is not None:
            w.metrics["plan_share_of_sampling"] = round(float(row.get("plan_s", 0.0)) / max(float(row.get("sample_s", 1.0)), 1e-9), 4)
            w.extra["commands"] = {"source": "planner", "internal_model": planner_spec.source, "warm_start": init,
                                   "particles": cp.planner.n_particles, "horizon": cp.planner.horizon,
                                   "replan_hz": cp.replan_hz}
        else:
            w.extra["commands"] = {"source": "w^T onehot(task)", "command_weights": list(ic.command_weights)}
    return StageResult(w.artifact, summary={"lines": [f"log: {w.artifact.path / 'train_log.csv'}"]})
