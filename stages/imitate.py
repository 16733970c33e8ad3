"""`dishctl imitate`: train pi(a|s,h) with multi-task PPO (paper Sec. 3.3) into an artifact.

Reads: optionally the imitate artifact named by --init (or 'deepmimic:<name>').
Writes: <run>/iter-<l>/imitate/ with latest.pt (checkpoint), ckpt_*.pt, train_log.csv.
An interrupted run keeps its partial folder; rerunning resumes from its last checkpoint.
"""

from __future__ import annotations

import math
import shutil
from typing import Any

from dishctl.errors import ConfigError
from dishctl.rl.config import ImitateConfig
from dishctl.rl.train import DEEPMIMIC_PREFIX, train
from dishctl.store import ArtifactKey, ArtifactStore
from stages._common import StageResult, no_progress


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


def run(cfg: Any, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        init: str | None = None, resume: bool = True, backend: str | None = None,
        ray_address: str | None = None) -> StageResult:
    ic = _imitate_config(cfg, iteration, backend, ray_address)
    env_cfg = getattr(cfg, "env", None)
    key = ArtifactKey(run=cfg.run, iteration=iteration, stage="imitate")
    inputs = []
    init_path = None
    if init is None:
        init = ic.init
    if init is not None and not init.startswith(DEEPMIMIC_PREFIX):
        art = store.get(init, stage="imitate")
        inputs.append(art)
        init_path = art.file("latest.pt")
    # total_samples and max_wall_s are left out of the identity: asking for more continues the same run
    stage_cfg = {"imitate": ic.model_dump(mode="json", exclude={"total_samples", "max_wall_s"}),
                 "env": env_cfg.model_dump(mode="json") if env_cfg is not None else None, "init": init}
    done = store.up_to_date(key, stage_cfg, inputs) if not force else None
    if done is not None and int(done.metrics.get("samples", 0)) >= ic.total_samples:
        return StageResult(done, up_to_date=True)
    with store.writer(key, stage_cfg, inputs, seed=ic.seed, force=force or done is not None) as w:
        if done is not None and resume and not (w.dir / "latest.pt").is_file():
            for name in done.manifest.get("files", {}):  # extend the finished run from its last checkpoint
                shutil.copy2(done.path / name, w.dir / name)
        res = train(ic, w.dir, init=init_path or init, resume=resume, progress=progress, env_config=env_cfg)
        row = res.last_row
        w.metrics.update(
            iterations=res.iteration, samples=res.samples, wall_s=round(res.wall_s, 1), worker_restarts=res.restarts,
            **{k: row[k] for k in row if k.startswith(("return_t", "ep_len_s_t", "reward_per_step"))
               and isinstance(row[k], float) and math.isfinite(row[k])},
        )
    return StageResult(w.artifact, summary={"lines": [f"log: {w.artifact.path / 'train_log.csv'}"]})
