"""How tight does the humanoid turn? Turning radius of a policy under constant commands, for sizing
the bug trap (configs/maps/bugtrap.yaml) to the humanoid rather than the unicycle.

    .venv/bin/python -m tools.turning_radius --policy artifacts/reference/iter-1/imitate \
        [--commands -1.5 -1 1 1.5] [--episodes 6] [--seconds 20] [--json runs/turning_radius.json]

Per command h, episodes of `--seconds` from random phases (the env switches to the clip of h's sign:
h < 0 left, h > 0 right; the policy's own training env without the training-only root-rotation
failure). Per episode, after 2 s of settling: the yaw rate (slope of the unwrapped heading), the
walking speed along the path smoothed over 1 s (the gait's sway removed), and the radius two ways:
speed / |yaw rate|, and a least-squares circle through the smoothed root path (they agree when the
humanoid walks an arc). A U-turn in place of a corridor needs a width of 2 r + 2 body radius; the
trap's corridor must be narrower than that at every command the planner may give (|h| <= u_bound).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from tools.command_switching import _env_for, _yaw_rate


def circle_fit(xy: np.ndarray) -> float:
    """Radius of the least-squares (Kasa) circle through points xy (N, 2)."""
    x, y = xy[:, 0], xy[:, 1]
    A = np.stack([2 * x, 2 * y, np.ones_like(x)], axis=1)
    b = x * x + y * y
    (cx, cy, c), *_ = np.linalg.lstsq(A, b, rcond=None)
    return float(math.sqrt(max(c + cx * cx + cy * cy, 0.0)))


def episode(env, act, h: float, seconds: float, seed: int, phase: float, settle_s: float = 2.0) -> dict:
    task = 0 if h < 0 else (2 if h > 0 else 1)
    s, info = env.reset(seed=seed, options={"task": task, "h": np.array([h]), "phase": phase})
    poses, fell = [np.asarray(info["planar_pose"], dtype=np.float64)], False
    for _ in range(int(round(seconds / env.dt))):
        s, r, term, trunc, info = env.step(act(s, np.array([h])))
        poses.append(np.asarray(info["planar_pose"], dtype=np.float64))
        if term or trunc:
            fell = bool(info.get("fell", term))
            break
    P = np.stack(poses)[int(round(settle_s / env.dt)):]
    if fell:
        P = P[: -int(round(1.0 / env.dt))]
    if len(P) < int(3.0 / env.dt):
        return {"h": h, "fell": fell, "seconds": len(poses) * env.dt, "yaw_dps": math.nan, "speed": math.nan,
                "r_ratio": math.nan, "r_circle": math.nan}
    w = int(round(1.0 / env.dt))  # 1 s moving average of the path: the gait's lateral sway removed
    kern = np.ones(w) / w
    S = np.stack([np.convolve(P[:, i], kern, mode="valid") for i in (0, 1)], axis=1)
    yaw_dps = _yaw_rate(P, env.dt)  # slope of the unwrapped heading, as command_switching.py measures it
    yaw = math.radians(yaw_dps)
    speed = float(np.sum(np.hypot(*np.diff(S, axis=0).T)) / ((len(S) - 1) * env.dt))
    return {"h": h, "fell": fell, "seconds": (len(poses) - 1) * env.dt, "yaw_dps": yaw_dps, "speed": speed,
            "r_ratio": speed / abs(yaw) if abs(yaw) > 1e-6 else math.inf, "r_circle": circle_fit(S)}


def _mean_std(rows: list[dict], key: str) -> tuple[float, float]:
    """(mean, std) of `key` over the rows; NaNs when there are none."""
    if not rows:
        return math.nan, math.nan
    v = [r[key] for r in rows]
    return float(np.mean(v)), float(np.std(v))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, help="imitate artifact folder or checkpoint (latest.pt)")
    ap.add_argument("--commands", type=float, nargs="+", default=[-1.5, -1.0, 1.0, 1.5])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--body-radius", type=float, default=0.45, help="the maps' body_radius (python -m tools.body_footprint)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from dishctl.rl.checkpoint import load_policy

    path = Path(args.policy)
    ckpt = path / "latest.pt" if path.is_dir() else path
    env, _ = _env_for(str(ckpt))
    act = load_policy(str(ckpt)).act
    rng = np.random.default_rng(args.seed)
    rows = [episode(env, act, h, args.seconds, args.seed + e, float(rng.uniform()))
            for h in args.commands for e in range(args.episodes)]
    print("| h | episodes | falls | yaw [deg/s] | speed [m/s] | r = v/|yaw| [m] | r circle fit [m] | U-turn width 2r + 2 body [m] |")
    print("|---|---|---|---|---|---|---|---|")
    summary = []
    for h in args.commands:
        rs = [r for r in rows if r["h"] == h]
        ok = [r for r in rs if math.isfinite(r["yaw_dps"])]
        yaw, spd, rr, rc = (_mean_std(ok, k) for k in ("yaw_dps", "speed", "r_ratio", "r_circle"))
        uturn = 2 * min(rr[0], rc[0]) + 2 * args.body_radius
        summary.append({"h": h, "episodes": len(rs), "falls": sum(r["fell"] for r in rs), "yaw_dps": yaw, "speed": spd,
                        "r_ratio": rr, "r_circle": rc, "uturn_width": uturn})
        print(f"| {h:+.1f} | {len(rs)} | {summary[-1]['falls']} | {yaw[0]:+.1f} ± {yaw[1]:.1f} | {spd[0]:.2f} ± {spd[1]:.2f} "
              f"| {rr[0]:.2f} ± {rr[1]:.2f} | {rc[0]:.2f} ± {rc[1]:.2f} | {uturn:.2f} |")
    tight = min(s["uturn_width"] for s in summary if math.isfinite(s["uturn_width"]))
    print(f"\nnarrowest U-turn over these commands: {tight:.2f} m (corridor must be narrower)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"policy": str(args.policy), "summary": summary, "episodes": rows}, indent=1))


if __name__ == "__main__":
    main()
