"""`dishctl navigate`: reach a map's goal by planning commands with the internal model.

Reads: a map YAML (`--map`, bare names resolve against configs/maps/), <run>/iter-<l>/imitate and
<run>/iter-<l>/fit-latent-<model>. Everything is validated before any simulation starts.
Writes: <run>/iter-<l>/navigate-<map>-<planner>-<model>/ with metrics.json, episodes.csv, the
top-down plot navigate.png and, with --video, navigate.mp4.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import torch

from dishctl.errors import ConfigError
from dishctl.planning.config import NavigateConfig
from dishctl.planning.maps import load_map
from dishctl.planning.navigate import humanoid_navigation, summarise, write_report
from dishctl.store import ArtifactKey, ArtifactStore
from stages._common import StageResult, no_progress, reuse_or_none
from stages.evaluate import load_internal_model, make_env, resolve_policy

PLANNERS = {"particle": "particle", "pf": "particle", "greedy": "greedy"}


def run(cfg: Any, store: ArtifactStore, *, iteration: int = 1, force: bool = False, progress=no_progress,
        map_name: str | None = None, planner: str | None = None, model: str | None = None,
        video: str | Path | None = None, policy: str | None = None) -> StageResult:
    nc: NavigateConfig = cfg.navigate
    if planner is not None and planner not in PLANNERS:
        raise ConfigError(f"--planner {planner!r}: expected 'particle' or 'greedy'")
    device = cfg.torch_device() if hasattr(cfg, "torch_device") else "cpu"
    seed = cfg.stage_seed("navigate", iteration) if hasattr(cfg, "stage_seed") else nc.seed
    nc = nc.model_copy(update={
        "map": map_name or nc.map, "model": model or nc.model, "seed": seed, "video": bool(video) or nc.video,
        "planner_kind": PLANNERS[planner] if planner else nc.planner_kind,
        "planner": nc.planner.model_copy(update={"device": device}),
    })  # fmt: skip
    if nc.model not in ("dish", "sas", "shs", "zaz"):
        raise ConfigError(f"--model {nc.model!r}: expected dish, sas, shs or zaz")

    # bad input fails here, before any simulation: the map, the policy, the model and its kind
    spec = load_map(nc.map)
    act, inputs = resolve_policy(store, cfg.run, iteration, policy)
    m_art = store.get(ArtifactKey(cfg.run, iteration, "fit-latent", nc.model), stage="fit-latent")
    internal = load_internal_model(m_art, nc.model, device)
    inputs.append(m_art)

    key = ArtifactKey(cfg.run, iteration, "navigate", variant=f"{spec.name}-{nc.planner_kind}-{nc.model}")
    # the map is identified by what it resolves to (its name; its content is hashed below), not the
    # string typed: `--map bugtrap.yaml` and `--map bugtrap` are the same stage config
    stage_cfg = {"navigate": {**nc.model_dump(mode="json"), "map": spec.name}, "map": spec.model_dump(mode="json"),
                 "env": cfg.env.model_dump(mode="json"), "policy": policy}
    done = reuse_or_none(store, key, stage_cfg, inputs, force)
    if done is not None:
        return done
    torch.set_num_threads(nc.num_threads)
    with store.writer(key, stage_cfg, inputs, seed=seed, force=force) as w:
        env, _ = make_env(cfg, spec.time_limit)
        try:
            rows, results, frames = humanoid_navigation(
                internal, env, act, spec, nc, video=nc.video,
                progress=lambda d, t, desc: progress(d, t, desc),
            )
        finally:
            env.close()
        title = f"{spec.name}: {nc.model}, {nc.planner_kind} planner"
        write_report(rows, results, spec, w.dir, title)
        if nc.video and frames:
            from dishctl.rl.playback import write_video

            write_video(frames, w.dir / "navigate.mp4", fps=nc.video_fps)
        w.metrics.update(summarise(rows))
    lines = [f"plot: {w.artifact.path / 'navigate.png'}"]
    mp4 = w.artifact.path / "navigate.mp4"
    if video and mp4.is_file():
        target = Path(video)
        if target.suffix.lower() == ".mp4" and target.resolve() != mp4.resolve():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(mp4, target)
            lines.append(f"video: {target}")
        else:
            lines.append(f"video: {mp4}")
    return StageResult(w.artifact, summary={"lines": lines})
