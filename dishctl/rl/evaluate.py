"""Running a learned pi(a|s,h) under fixed commands: survival, reward and yaw rate per episode.

Used by `python -m tools.yaw_by_command` and by `dishctl play`: the check that the command steers
(left turn = positive yaw rate; DESIGN conventions).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np


def run_episode(env, act: Callable[[np.ndarray, np.ndarray], np.ndarray], h: np.ndarray, task: int,
                seconds: float, seed: int, phase: float | None = None, fall_margin_s: float = 1.0) -> dict[str, Any]:
    """One episode of at most `seconds` under constant command h, reference clip of `task`.

    Yaw rate [rad/s]: least-squares slope of the unwrapped yaw (info['planar_pose'] = (X, Y, yaw))
    against time, over the episode minus its last `fall_margin_s` when it fell (a falling body
    spins); NaN if under 1 s remains. Returns survival time, fell, mean reward, yaw rate, speed
    (distance / time over the same window) and the planar path."""
    obs, info = env.reset(seed=seed, options={"task": int(task), "h": np.asarray(h, dtype=np.float64), "phase": phase})
    dt = float(env.dt)
    poses = [np.asarray(info["planar_pose"], dtype=np.float64)]
    rewards = []
    fell = False
    for _ in range(int(round(seconds / dt))):
        obs, r, terminated, truncated, info = env.step(act(obs, h))
        rewards.append(r)
        poses.append(np.asarray(info["planar_pose"], dtype=np.float64))
        if terminated or truncated:
            fell = bool(info.get("fell", terminated))
            break
    P = np.stack(poses)  # (K+1, 3)
    T = (len(P) - 1) * dt
    W = P[: max(1, len(P) - int(round(fall_margin_s / dt)))] if fell else P  # the window the rates use
    Tw = (len(W) - 1) * dt
    yaw = np.unwrap(W[:, 2])
    t = np.arange(len(W)) * dt
    ok = Tw >= 1.0
    return {
        "h": float(np.asarray(h).reshape(-1)[0]), "task": int(task), "seed": int(seed),
        "survival_s": T, "fell": fell, "reward_per_step": float(np.mean(rewards)) if rewards else math.nan,
        "yaw_rate": float(np.polyfit(t, yaw, 1)[0]) if ok else math.nan,
        "speed": float(np.linalg.norm(W[-1, :2] - W[0, :2]) / Tw) if ok else math.nan,
        "path": P,
    }


def yaw_by_command(env, act, commands: list[float], task_of: Callable[[float], int], episodes: int,
                   seconds: float, seed: int = 0) -> list[dict[str, Any]]:
    """`episodes` episodes per command h (seeds seed..seed+episodes-1, the same for every h)."""
    rows = []
    for h in commands:
        for e in range(episodes):
            rows.append(run_episode(env, act, np.array([h]), task_of(h), seconds, seed + e))
    return rows


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, float]]:
    """Per command: mean / std of yaw rate [rad/s and deg/s], mean survival, fall fraction."""
    out = []
    for h in sorted({r["h"] for r in rows}):
        rs = [r for r in rows if r["h"] == h]
        y = np.array([r["yaw_rate"] for r in rs])
        out.append({"h": h, "episodes": len(rs), "yaw_episodes": int(np.isfinite(y).sum()), "yaw_rate_mean": float(np.nanmean(y)), "yaw_rate_std": float(np.nanstd(y)),
                    "yaw_deg_s_mean": float(np.degrees(np.nanmean(y))),
                    "survival_s_mean": float(np.mean([r["survival_s"] for r in rs])),
                    "fall_frac": float(np.mean([r["fell"] for r in rs])),
                    "reward_per_step": float(np.nanmean([r["reward_per_step"] for r in rs])),
                    "speed_mean": float(np.nanmean([r["speed"] for r in rs]))})
    return out
