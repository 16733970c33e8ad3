"""The walker's targets (issue 9): constant commands, and commands that jump while it walks.

    .venv/bin/python -m tools.command_switching --policy artifacts/reference/iter-1/imitate \
        [--episodes 20] [--seconds 20] [--switch 1,3] [--continuous] [--json out.json]

Constant h: `episodes` episodes of `seconds` per h in {-1, 0, +1}, random start phases (the same
phases for every h), deterministic mean action, the task clip of h as reference (the motion does not
depend on it: the policy sees only the clip phase, shared by the walker clips). Reported per h: yaw
rate (least-squares slope of the unwrapped heading, deg/s; left = positive), speed (path length /
time), survival (episodes that reach `seconds`).

Switching: `episodes` episodes of `seconds` where h jumps every U(a, b) s to another value of
{-1, 0, +1} (or, with --continuous, to U(-1, 1)); the env switches the task clip with it, as in
training. Reported: survival, and the yaw rate per unit of h: the slope of a line fitted to
(h, yaw rate) over the constant-h stretches, leaving out the first 0.5 s after each jump.

The env is the policy's own training env minus the training-only root-rotation failure: a user's env.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

COMMANDS = (-1.0, 0.0, 1.0)


def _env_for(policy_path: str):
    from dishctl.rl.checkpoint import load_checkpoint
    from dishctl.sim.config import EnvConfig
    from dishctl.sim.env import HumanoidImitationEnv

    d = load_checkpoint(policy_path)
    cfg = json.loads(d["env"]["config"])
    cfg["root_rot_fail_deg"] = None
    return HumanoidImitationEnv(EnvConfig(**cfg)), d


def _yaw_rate(P: np.ndarray, dt: float) -> float:
    if len(P) < int(1.0 / dt):
        return math.nan
    t = np.arange(len(P)) * dt
    return float(np.degrees(np.polyfit(t, np.unwrap(P[:, 2]), 1)[0]))


def _path_speed(P: np.ndarray, dt: float) -> float:
    return float(np.sum(np.hypot(*np.diff(P[:, :2], axis=0).T)) / max((len(P) - 1) * dt, dt))


def constant(env, act, w: list[float], episodes: int, seconds: float, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0, 1, episodes)
    rows = []
    for h in COMMANDS:
        task = int(np.argmin([abs(h - x) for x in w]))
        for e in range(episodes):
            s, info = env.reset(seed=seed + e, options={"task": task, "h": np.array([h]), "phase": float(phases[e])})
            P = [info["planar_pose"]]
            fell = False
            terms: dict[str, list[float]] = {}
            for _ in range(int(round(seconds / env.dt))):
                s, r, term, trunc, info = env.step(act(s, np.array([h])))
                P.append(info["planar_pose"])
                for name, v in info["reward_terms"].items():
                    terms.setdefault(name, []).append(float(v))
                terms.setdefault("reward", []).append(float(r))
                if term or trunc:
                    fell = bool(info["fell"])
                    break
            P = np.asarray(P)
            rows.append({"h": h, "survived": (not fell) and (len(P) - 1) * env.dt >= seconds - 1e-6,
                         "seconds": (len(P) - 1) * env.dt, "yaw_dps": _yaw_rate(P[:-30] if fell else P, env.dt),
                         "speed": _path_speed(P, env.dt), "terms": {k: float(np.mean(v)) for k, v in terms.items()}})
    return rows


def switching(env, act, w: list[float], episodes: int, seconds: float, seed: int, every: tuple[float, float],
              continuous: bool) -> tuple[list[dict], list[tuple[float, float]]]:
    rng = np.random.default_rng(seed + 10_000)
    rows, stretches = [], []
    settle = int(round(0.5 / env.dt))
    for e in range(episodes):
        h = float(rng.choice(COMMANDS)) if not continuous else float(rng.uniform(-1, 1))
        task = int(np.argmin([abs(h - x) for x in w]))
        s, info = env.reset(seed=seed + e, options={"task": task, "h": np.array([h]), "phase": float(rng.uniform())})
        n = int(round(seconds / env.dt))
        next_jump = int(round(rng.uniform(*every) / env.dt))
        cur: list[np.ndarray] = []
        fell, jumps = False, 0
        for k in range(1, n + 1):
            if k == next_jump:
                if len(cur) > settle + int(1.0 / env.dt):
                    stretches.append((h, _yaw_rate(np.asarray(cur[settle:]), env.dt)))
                cur = []
                if continuous:
                    h = float(rng.uniform(-1, 1))
                else:
                    h = float(rng.choice([c for c in COMMANDS if c != h]))
                env.switch_task(int(np.argmin([abs(h - x) for x in w])), np.array([h]))
                jumps += 1
                next_jump = k + int(round(rng.uniform(*every) / env.dt))
            s, r, term, trunc, info = env.step(act(s, np.array([h])))
            cur.append(info["planar_pose"])
            if term or trunc:
                fell = bool(info["fell"])
                break
        rows.append({"survived": not fell and k == n, "seconds": k * env.dt, "jumps": jumps})
    return rows, stretches


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, help="imitate checkpoint file or artifact folder")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--switch", default="1,3", help="a,b: h jumps every U(a, b) s")
    ap.add_argument("--continuous", action="store_true", help="jump to U(-1, 1) instead of another of -1/0/+1")
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--json", default=None, help="also write the figures here")
    a = ap.parse_args()
    torch.set_num_threads(1)
    from dishctl.rl.checkpoint import load_policy

    env, d = _env_for(a.policy)
    pol = load_policy(a.policy)
    w = list(pol.command_weights)
    every = tuple(float(x) for x in a.switch.split(","))
    print(f"policy {a.policy}: {d['samples']:,} samples; {a.episodes} episodes x {a.seconds:.0f} s, mean action")
    const = constant(env, pol.act, w, a.episodes, a.seconds, a.seed)
    out: dict = {"policy": str(a.policy), "samples": int(d["samples"]), "constant": {}}
    print(f"| h | yaw rate deg/s (mean +- std) | speed m/s | survived {a.seconds:.0f} s | "
          "reward / root / pose / vel / ee / com per step (task clip, synced) |")
    print("|---|---|---|---|---|")
    for h in COMMANDS:
        rs = [r for r in const if r["h"] == h]
        y = np.array([r["yaw_dps"] for r in rs])
        sp = np.array([r["speed"] for r in rs])
        surv = sum(r["survived"] for r in rs)
        tm = {k: float(np.mean([r["terms"][k] for r in rs])) for k in ("reward", "root", "pose", "vel", "ee", "com")}
        out["constant"][str(h)] = {"yaw_dps": float(np.nanmean(y)), "yaw_std": float(np.nanstd(y)),
                                   "speed": float(np.mean(sp)), "survived": surv, "episodes": len(rs), "terms": tm}
        print(f"| {h:+.0f} | {np.nanmean(y):+.1f} +- {np.nanstd(y):.1f} | {np.mean(sp):.2f} | {surv}/{len(rs)} | "
              + " / ".join(f"{tm[k]:.3f}" for k in ("reward", "root", "pose", "vel", "ee", "com")) + " |")
    rows, stretches = switching(env, pol.act, w, a.episodes, a.seconds, a.seed, every, a.continuous)
    surv = sum(r["survived"] for r in rows)
    H = np.array([s[0] for s in stretches])
    Y = np.array([s[1] for s in stretches])
    ok = np.isfinite(Y)
    slope, icpt = (np.polyfit(H[ok], Y[ok], 1) if ok.sum() >= 2 else (math.nan, math.nan))
    out["switching"] = {"survived": surv, "episodes": len(rows), "every_s": list(every), "continuous": a.continuous,
                        "jumps": int(sum(r["jumps"] for r in rows)), "yaw_dps_per_h": float(slope),
                        "yaw_dps_at_h0": float(icpt), "stretches": int(ok.sum()),
                        "mean_seconds": float(np.mean([r["seconds"] for r in rows]))}
    print(f"switching every U{every} s ({'continuous' if a.continuous else '-1/0/+1'}): survived {surv}/{len(rows)}, "
          f"{out['switching']['jumps']} jumps, mean survival {out['switching']['mean_seconds']:.1f} s; "
          f"yaw rate {slope:+.1f} deg/s per unit h (intercept {icpt:+.1f}) over {int(ok.sum())} stretches")
    env.close()
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
