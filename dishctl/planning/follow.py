"""Trajectory following of a user's path (`dishctl follow`): the evaluate protocol on any path.

The episodes are Table Comp1's (`dishctl.planning.evaluate`): the planner follows the reference's
horizontal root path with r_k = -|p_ref_k - p_k|^2 (`TrackingReward`), replanned at
`evaluate.controller.replan_hz`, after a lead-in of `evaluate.lead_in_s` under the straight task's
command; the metrics are the same functions (ref-true, cross-track, speed over the reference's,
plan-ref, plan-true and their executed segments, reconstruction; F where it fell). Only the
reference differs: the user's path (`dishctl.planning.paths`), time-indexed at its times, at a
given speed, or at the walker's pace measured on the straight task before the episodes.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from dishctl.latent.base import InternalModel
from dishctl.planning.config import EvaluateConfig
from dishctl.planning.controller import EpisodeResult
from dishctl.planning.evaluate import (
    EXTRA_METRICS,
    METRICS,
    TRUE_PATH_METRICS,
    EpisodeMetrics,
    EvaluationReport,
    draw_episode,
    episode_metrics,
    run_following_episode,
    save_panels,
)
from dishctl.planning.follow_config import FollowConfig
from dishctl.planning.maps import MapSpec
from dishctl.planning.paths import PathSpec, pace_warning, place, reference

REF_DT = 0.1  # the reference's sampling [s] (as evaluate's)


@dataclass
class FollowReport:
    """Every episode's metrics and result, the reference speed and where it came from, warnings."""

    path: str
    episodes: list[EpisodeMetrics]
    results: list[EpisodeResult]
    speed: float | None  # the reference's speed [m/s] (None: a path with times)
    speed_source: str  # 'times', 'config', 'file', 'measured' or 'walker.speed' (the walker fell while measured)
    walker_speed: float | None  # measured pace [m/s] (None where not measured)
    duration: float
    collisions: list[int] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        """Mean / std / falls of every Comp1 metric over the episodes (`EvaluationReport.cell`)."""
        ep = self.episodes
        cell = EvaluationReport(ep).cell(ep[0].model, None, ep[0].iteration) if ep else {}
        return {**cell, "collisions": int(sum(self.collisions)), "ref_speed": self.speed, "speed_source": self.speed_source,
                "walker_speed": self.walker_speed, "duration": self.duration}


def measure_speed(env, policy: Callable[[np.ndarray, np.ndarray], np.ndarray], seconds: float, seed: int) -> float | None:
    """The walker's pace [m/s]: the root's net planar displacement over `seconds` at the straight
    task's command (h = w^T t), from a reset at a random phase; None if it fell."""
    from dishctl.planning.scene import reset_at

    obs, info = reset_at(env, (0.0, 0.0, 0.0), seed, task=1, phase=float(np.random.default_rng(seed).random()))
    h = np.asarray(env.h, dtype=np.float32).reshape(-1)
    p0 = np.asarray(info["planar_pose"], dtype=np.float64)[:2]
    n = max(1, int(round(seconds / env.dt)))
    for _ in range(n):
        obs, _, _, _, info = env.step(policy(obs, h))
        if info.get("fell"):
            return None
    return float(np.linalg.norm(np.asarray(info["planar_pose"], dtype=np.float64)[:2] - p0) / (n * env.dt))


def reference_speed(spec: PathSpec, cfg: FollowConfig) -> tuple[float | None, str]:
    """(speed, source) the reference runs at before anything is measured: 'times' (None), 'config',
    'file', or (None, 'measured') when the walker's pace decides."""
    if spec.times is not None:
        return None, "times"
    if cfg.speed is not None:
        return cfg.speed, "config"
    if spec.speed is not None:
        return spec.speed, "file"
    return None, "measured"


def humanoid_path_following(
    model: InternalModel,
    model_name: str,
    env,
    policy: Callable[[np.ndarray, np.ndarray], np.ndarray],
    spec: PathSpec,
    cfg: FollowConfig,
    ev: EvaluateConfig,
    world: MapSpec | None = None,
    iteration: int = 1,
    progress: Callable[[int, int, str], None] | None = None,
) -> FollowReport:
    """cfg.episodes episodes of the physics humanoid following `spec` (see the module docstring).
    Episode e (seed cfg.seed + e, start phase drawn from it) starts at the path's first waypoint
    heading along it, after `ev.lead_in_s` of running start (`navigate.running_start`, shortened
    where the map leaves less room); without a map the reference is then placed on the walker's
    pose. Command-searching models drive pi(a|s,h) = `policy`, action-searching ones their actions."""
    from dishctl.planning.navigate import running_start
    from dishctl.planning.scene import HumanoidPlant, attach_map

    speed, source = reference_speed(spec, cfg)
    warnings: list[str] = []
    walker_speed = measure_speed(env, policy, cfg.speed_probe_s, cfg.seed)
    if walker_speed is None:
        warnings.append(f"{spec.name}: the walker fell while its pace was measured"
                        + (f"; the reference runs at walker.speed {cfg.walker.speed} m/s" if source == "measured" else ""))
    if source == "measured":
        speed = walker_speed if walker_speed is not None else cfg.walker.speed
        source = "measured" if walker_speed is not None else "walker.speed"
    elif walker_speed is not None:  # a speed or times the user gave: warn where the walker walks another pace
        times = spec.times or [0.0, 1.0]  # (source 'times' when speed is None)
        mean = speed if speed is not None else spec.length / (times[-1] - times[0])
        w = pace_warning(mean, walker_speed, spec.name)
        warnings += [w] if w else []
    ref, duration = reference(spec, speed, REF_DT)
    ev = ev.model_copy(update={"episode_s": cfg.episode_s or duration})
    if world is not None and not env.obstacle_bodies:
        attach_map(env, world)
    path_pose = spec.start_pose()
    report = FollowReport(spec.name, [], [], speed, source, walker_speed, duration, warnings=warnings)
    for e in range(cfg.episodes):
        seed = cfg.seed + e
        phase = float(np.random.default_rng(seed).random())
        obs, info, history = running_start(env, policy, path_pose, seed, phase, ev.lead_in_s, model, world)
        ref_e = ref if world is not None else place(ref, path_pose, np.asarray(info["planar_pose"], dtype=np.float64))
        plant = HumanoidPlant(env, policy if model.control == "h" else None, obs, info, control=model.control)
        res = run_following_episode(model, plant, ref_e, REF_DT, ev, torch.Generator().manual_seed(seed), history)
        report.episodes.append(episode_metrics(model_name, spec.name, e, seed, model, res, REF_DT, ev, iteration=iteration))
        report.results.append(res)
        report.collisions.append(int(res.collisions))
        if progress is not None:
            progress(e + 1, cfg.episodes, f"{spec.name}/{e}")
    return report


def manifest_metrics(report: FollowReport) -> dict:
    """The summary as the manifest holds it: a metric on the executed path is None (F) where the
    walker fell, as in evaluate's Comp1."""
    s = report.summary()
    fell = bool(s.get("fell"))
    out = {k: (None if (fell and k in TRUE_PATH_METRICS) else _finite(v)) for k, v in s.items()
           if k in METRICS + EXTRA_METRICS}
    return {**out, **{k: s[k] for k in ("falls", "episodes", "collisions", "ref_speed", "speed_source", "walker_speed", "duration")},
            "warnings": report.warnings}


def _finite(v):
    return v if not isinstance(v, float) or math.isfinite(v) else None


def write_report(report: FollowReport, out_dir: str | Path, world: MapSpec | None = None, plots: bool = True,
                 title: str = "") -> dict[str, Path]:
    """metrics.json (summary with std, episodes, warnings), episodes.csv and (plots) follow.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = [e.as_dict() | {"collisions": c} for e, c in zip(report.episodes, report.collisions)]
    summary = {k: _finite(v) for k, v in report.summary().items()}
    (out / "metrics.json").write_text(json.dumps({"path": report.path, "summary": summary, "episodes": rows,
                                                  "warnings": report.warnings}, indent=2, default=_finite))
    with (out / "episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["model"])
        w.writeheader()
        w.writerows(rows)
    files = {"metrics.json": out / "metrics.json", "episodes.csv": out / "episodes.csv"}
    if plots:
        files["follow.png"] = plot_path_following(report.results, out / "follow.png", title or report.path, world)
    return files


def plot_path_following(results: list[EpisodeResult], path: str | Path, title: str = "", world: MapSpec | None = None) -> Path:
    """Top-down: the reference (dashed), every plan (thin orange) and the executed root path of each
    episode, over the map's obstacles when there is one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(1, len(results))
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 4.6), squeeze=False)
    for i, (ax, r) in enumerate(zip(axes[0], results)):
        if world is not None:
            from dishctl.planning.navigate import draw_map

            draw_map(ax, world)
        if r.reference is not None:
            ax.plot(r.reference[:, 0], r.reference[:, 1], "k--", lw=1.5, label="reference")
        draw_episode(ax, r, lw=0.6, alpha=0.6)
        ax.set_title(f"episode {i}", fontsize=9)
    return save_panels(fig, axes, path, title)
