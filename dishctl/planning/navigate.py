"""Navigation to a goal through a map's obstacles (Sec. 4.3, App. "Navigation Tasks").

The controller plans with the navigation reward r_k = -|p_goal - p_k|^2 - 1e5 is_crashed +
1e4 is_reached at 4 Hz and runs the plant until the goal disc is reached, the time limit passes,
or the humanoid falls. `planner_kind='greedy'` is the no-planning baseline (horizon of one step,
`PlannerConfig.greedy`). Per episode we report success (goal reached without a fall), time to
goal, path length, minimum clearance (root to the nearest obstacle surface), collisions (contact
events with obstacle bodies), falls, and a top-down plot with the planned paths of every
replanning.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from dishctl.latent.base import InternalModel
from dishctl.planning.config import NavigateConfig, PlannerConfig
from dishctl.planning.controller import EpisodeResult, HierarchicalController, Plant
from dishctl.planning.maps import MapSpec
from dishctl.planning.rewards import navigation_reward
from dishctl.planning.workers import HumanoidSetup
from dishctl.pool import SeededPool
from dishctl.registry import PLANNERS


def particle_planner(cfg: PlannerConfig) -> PlannerConfig:
    """Algorithm 1 as configured."""
    return cfg


def greedy_planner(cfg: PlannerConfig) -> PlannerConfig:
    """The one-step greedy form of the planner (the no-planning baseline)."""
    return cfg.greedy()


def planner_config(cfg: NavigateConfig) -> PlannerConfig:
    """The planner of `cfg.planner_kind` (`dishctl.registry.PLANNERS`)."""
    return PLANNERS.load(cfg.planner_kind)(cfg.planner)


def run_navigation_episode(
    model: InternalModel,
    plant: Plant,
    spec: MapSpec,
    cfg: NavigateConfig,
    generator: torch.Generator,
    on_step: Callable[[float, Plant], None] | None = None,
    history: tuple[np.ndarray, np.ndarray] | None = None,
) -> EpisodeResult:
    """One episode from the plant's current state (already placed at the map's start), with the
    model-step `history` before it (a running start's frames and commands) when there is one."""
    ccfg = cfg.controller
    if model.control == "a" and not ccfg.apply_sequence:
        ccfg = ccfg.model_copy(update={"apply_sequence": True})
    reward = navigation_reward(spec, cfg.crash_penalty, cfg.reach_bonus, cfg.bounds_are_walls, cfg.clearance_margin,
                                cfg.crash_depth_weight, cfg.goal_distance.kind,
                                getattr(cfg.goal_distance, "route_margin", 0.0))
    ctl = HierarchicalController(model, planner_config(cfg), ccfg, generator)
    return ctl.run(plant, reward, spec.time_limit, goal=spec.goal_xy, goal_radius=spec.goal.radius, on_step=on_step,
                   history=history)


def navigation_metrics(res: EpisodeResult, spec: MapSpec) -> dict:
    """Success, time to goal, path length, min clearance, collisions and falls of an episode."""
    geo = spec.obstacle_set()
    p = torch.as_tensor(res.poses[:, :2], dtype=torch.float32)
    clearance = geo.distance(p).numpy() if geo.n else np.full(len(p), np.inf)
    final = float(np.linalg.norm(res.poses[-1, :2] - spec.goal_xy))
    return {
        "success": bool(res.reached and not res.fell),
        "reached": bool(res.reached),
        "time_to_goal": res.time_to_goal,
        "duration": res.duration,
        "path_length": res.path_length(),
        "min_clearance": float(clearance.min()),
        "body_radius": spec.body_radius,
        "collisions": int(res.collisions),
        "contact_seconds": float(res.contacts.sum() * (res.t[1] - res.t[0])) if len(res.t) > 1 else 0.0,
        "fell": bool(res.fell),
        "fall_time": res.fall_time,
        "final_distance": final,
        "n_plans": len(res.plans),
        "plan_ms_mean": 1e3 * res.plan_seconds / max(1, len(res.plans)),
    }


def summarise(rows: list[dict]) -> dict:
    """Success rate and means over episodes (time to goal over the successful ones)."""
    ok = [r for r in rows if r["success"]]
    return {
        "episodes": len(rows),
        "successes": len(ok),
        "success_rate": len(ok) / max(1, len(rows)),
        "time_to_goal_mean": float(np.mean([r["time_to_goal"] for r in ok])) if ok else None,
        "path_length_mean": float(np.mean([r["path_length"] for r in rows])) if rows else None,
        "min_clearance": float(np.min([r["min_clearance"] for r in rows])) if rows else None,
        "collisions": int(sum(r["collisions"] for r in rows)),
        "falls": int(sum(r["fell"] for r in rows)),
    }


def draw_map(ax, spec: MapSpec) -> None:
    """Obstacles (with their inflation by body_radius dashed), bounds, start and goal."""
    import math

    from matplotlib import patches

    b = spec.bounds
    ax.add_patch(patches.Rectangle((b.x_min, b.y_min), b.x_max - b.x_min, b.y_max - b.y_min, fill=False, ec="0.5", lw=1))
    for ob in spec.obstacles:
        ob.draw(ax, spec.body_radius)
    ax.add_patch(patches.Circle((spec.goal.x, spec.goal.y), spec.goal.radius, color="tab:green", alpha=0.5))
    s = spec.start
    ax.plot(s.x, s.y, "ko", ms=5)
    yaw = math.radians(s.yaw_deg)
    ax.arrow(s.x, s.y, 0.5 * math.cos(yaw), 0.5 * math.sin(yaw), head_width=0.15, color="k")


def plot_navigation(results: list[EpisodeResult], spec: MapSpec, path: str | Path, title: str = "", labels: list[str] | None = None) -> Path:
    """Top-down view: obstacles, goal, executed paths, and the planned mean path of every
    replanning (thin orange)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7 * (spec.bounds.y_max - spec.bounds.y_min) / (spec.bounds.x_max - spec.bounds.x_min) + 0.6))
    draw_map(ax, spec)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, r in enumerate(results):
        for j, pr in enumerate(r.plans):
            ax.plot(pr.path[:, 0], pr.path[:, 1], color="tab:orange", lw=0.5, alpha=0.45, label="planned" if (i == 0 and j == 0) else None)
        lab = labels[i] if labels else f"episode {i}"
        status = "reached" if r.reached else ("fell" if r.fell else "not reached")
        ax.plot(r.poses[:, 0], r.poses[:, 1], color=colors[i % len(colors)], lw=2, label=f"{lab}: {status}")
        if r.fell:
            ax.plot(*r.poses[-1, :2], "rx", ms=10, mew=2)
    b = spec.bounds
    ax.set_xlim(b.x_min - 0.3, b.x_max + 0.3)
    ax.set_ylim(b.y_min - 0.3, b.y_max + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.grid(alpha=0.25)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title or spec.name)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def write_report(rows: list[dict], results: list[EpisodeResult], spec: MapSpec, out_dir: str | Path, title: str = "") -> dict[str, Path]:
    """metrics.json (episodes and summary), episodes.csv and the top-down plot navigate.png."""
    import csv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps({"map": spec.name, "summary": summarise(rows), "episodes": rows}, indent=2))
    with (out / "episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["success"])
        w.writeheader()
        w.writerows(rows)
    png = plot_navigation(results, spec, out / "navigate.png", title)
    return {"metrics.json": out / "metrics.json", "episodes.csv": out / "episodes.csv", "navigate.png": png}


def navigation_episode(model: InternalModel, env, policy: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
                       spec: MapSpec, cfg: NavigateConfig, e: int, on_start: Callable[[], None] | None = None,
                       on_step: Callable[[float, Plant], None] | None = None) -> tuple[dict, EpisodeResult]:
    """Episode e of `humanoid_navigation` (seed cfg.seed + e) on `env` with the map already built
    in: its metrics row and its result. `on_start()` is called after the running start, `on_step`
    after every control step (video frames)."""
    from dishctl.planning.scene import HumanoidPlant

    seed = cfg.seed + e
    phase = float(np.random.default_rng(seed).random())
    obs, info, history = running_start(env, policy, spec.start.pose, seed, phase, cfg.lead_in_s, model, spec)
    plant = HumanoidPlant(env, policy if model.control == "h" else None, obs, info, control=model.control)
    if on_start is not None:
        on_start()
    res = run_navigation_episode(model, plant, spec, cfg, torch.Generator().manual_seed(seed), on_step=on_step,
                                 history=history)
    return {"episode": e, "seed": seed, **navigation_metrics(res, spec)}, res


def humanoid_navigation(
    model: InternalModel,
    env,
    policy: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
    spec: MapSpec,
    cfg: NavigateConfig,
    video: bool = False,
    progress: Callable[[int, int, str], None] | None = None,
) -> tuple[list[dict], list[EpisodeResult], list[np.ndarray]]:
    """cfg.episodes navigation episodes of the physics humanoid on `spec` (obstacles built into
    `env`'s scene once), in this process. Episode e starts at the map's start pose on the straight
    clip with a start phase from seed cfg.seed + e. Returns (metrics rows, results, video frames of
    episode 0)."""
    from dishctl.planning.scene import attach_map, render_topdown

    if not env.obstacle_bodies:
        attach_map(env, spec)
    frames: list[np.ndarray] = []
    every = max(1, int(round(1.0 / (env.dt * cfg.video_fps))))
    rows, results = [], []
    for e in range(cfg.episodes):
        on_start = on_step = None
        if video and e == 0:
            def on_start():
                frames.append(render_topdown(env))

            counter = {"n": 0}

            def on_step(t, _plant, counter=counter):
                counter["n"] += 1
                if counter["n"] % every == 0:
                    frames.append(render_topdown(env))

        row, res = navigation_episode(model, env, policy, spec, cfg, e, on_start, on_step)
        rows.append(row)
        results.append(res)
        if progress is not None:
            progress(e + 1, cfg.episodes, f"navigate {spec.name}")
    return rows, results, frames


class _NavigationWorker:
    """A worker's world (`HumanoidSetup.build`, its only model and that model's policy) with the map built in."""

    def __init__(self, setup: HumanoidSetup, spec: MapSpec, cfg: NavigateConfig):
        from dishctl.planning.scene import attach_map

        self.world, self.spec, self.cfg = setup.build(cfg.num_threads), spec, cfg
        (key,) = self.world.models
        self.model, self.policy = self.world.models[key], self.world.policies.get(key)
        attach_map(self.world.env, spec)

    def close(self) -> None:
        self.world.close()


def _navigation_job(w: _NavigationWorker, job: tuple[int, int]) -> tuple[dict, EpisodeResult]:
    return navigation_episode(w.model, w.world.env, w.policy, w.spec, w.cfg, job[0])


def humanoid_navigation_workers(
    setup: HumanoidSetup,
    spec: MapSpec,
    cfg: NavigateConfig,
    video: bool = False,
    progress: Callable[[int, int, str], None] | None = None,
) -> tuple[list[dict], list[EpisodeResult], list[np.ndarray]]:
    """`humanoid_navigation` on the world of `setup` (one model, driving `setup.policies` of its
    key), its episodes in cfg.workers processes of `dishctl.pool.SeededPool`, each building the world
    and the map once (cfg.workers = 1 or a single episode: in this process). The rows are those of a
    single process, episode for episode. With `video` every episode runs in this process, where the
    frames of episode 0 are drawn (shipping a 40 s episode's frames back from a worker costs more
    than the episodes gain)."""
    if video:
        world = setup.build(cfg.num_threads)
        try:
            (key,) = world.models
            return humanoid_navigation(world.models[key], world.env, world.policies.get(key), spec, cfg, True, progress)
        finally:
            world.close()
    jobs = [(e, cfg.seed + e) for e in range(cfg.episodes)]
    timeout_s = max(600.0, 60.0 * (spec.time_limit + cfg.lead_in_s))  # a hung worker, not a slow one
    rows, results = [], []
    with SeededPool(min(cfg.workers, len(jobs)), _NavigationWorker, (setup, spec, cfg), _navigation_job,
                    timeout_s=timeout_s, label="navigate") as pool:
        for n, (_, (row, res)) in enumerate(pool.run(jobs), start=1):
            rows.append(row)
            results.append(res)
            if progress is not None:
                progress(n, cfg.episodes, f"navigate {spec.name}")
    return rows, results, []


def free_run_fraction(spec: MapSpec, start_xy, back_xy, step: float = 0.02) -> float:
    """The largest s in [0, 1] for which the straight walk from start_xy - s (start_xy - back_xy) to
    start_xy keeps `spec.body_radius` from every obstacle and inside the arena's bounds by as much
    (checked every `step` metres along it)."""
    a = np.asarray(start_xy, dtype=np.float64)[:2]
    d = a - np.asarray(back_xy, dtype=np.float64)[:2]
    length = float(np.hypot(*d))
    if length == 0.0:
        return 1.0
    s = np.linspace(0.0, 1.0, max(2, int(np.ceil(length / step)) + 1))
    pts = a[None] - s[:, None] * d[None]
    r = float(spec.body_radius)
    p = torch.as_tensor(pts, dtype=torch.float32)
    ok = spec.bounds2d().inside_distance(p).numpy() >= r
    geo = spec.obstacle_set()
    if geo.n:
        ok &= geo.distance(p).numpy() >= r
    bad = np.flatnonzero(~ok)
    if not len(bad):
        return 1.0
    return float(s[bad[0] - 1]) if bad[0] > 0 else 0.0


def running_start(env, policy: Callable[[np.ndarray, np.ndarray], np.ndarray] | None, start, seed: int, phase: float,
                  seconds: float, model: InternalModel, spec: MapSpec | None = None
                  ) -> tuple[np.ndarray, dict, tuple[np.ndarray, np.ndarray] | None]:
    """Reset `env` for a navigation episode from planar pose `start` on the straight clip at `phase`.
    With `seconds` > 0 the reset is moved back along the start heading by the clip's own displacement
    over `seconds` and the humanoid walks that long under pi(a|s,h) at the straight task's command
    (`dishctl.planning.evaluate.lead_in`), so it begins near `start` in mid-gait. With a map `spec`
    whose free room behind the start is shorter (`free_run_fraction`), the distance and the time are
    shortened by the same fraction (to whole model steps; none left = no lead-in). Returns (obs, info,
    history): history (model-step frames and the controls between them) is None without a lead-in."""
    from dishctl.planning.evaluate import lead_in
    from dishctl.planning.scene import reference_path, reset_at

    obs, info = reset_at(env, start, seed, task=1, phase=phase)
    if seconds <= 0:
        return obs, info, None
    if policy is None:
        raise ValueError("navigate.lead_in_s > 0 needs the policy pi(a|s,h) to walk the running start")
    start = np.asarray(start, dtype=np.float64)

    def behind(t: float) -> np.ndarray:  # the start moved back by the clip's own walk over t seconds
        path = reference_path(env, t, dt=min(0.1, t))
        return np.concatenate([start[:2] - (path[-1] - path[0]), start[2:]])

    back = behind(seconds)
    frac = 1.0 if spec is None else free_run_fraction(spec, start[:2], back[:2])
    if frac < 1.0:
        n_model = int(np.floor(frac * seconds / model.dt + 1e-9))
        if n_model <= 0:
            return obs, info, None
        seconds = n_model * model.dt
        back = behind(seconds)
    obs, info = reset_at(env, back, seed, task=1, phase=phase)
    return lead_in(env, policy, obs, info, seconds, model.dt, record_actions=model.control == "a")
