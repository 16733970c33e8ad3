"""How far the walking humanoid's body reaches from its root, in the horizontal plane: the radius a
map's obstacles must be inflated by (`body_radius`) for the planner's collision test to mean contact.

    .venv/bin/python -m tools.body_footprint --policy artifacts/reference/iter-1/imitate \
        [--commands -1.5 -1 0 1 1.5] [--episodes 4] [--seconds 10] [--json out.json]

The planner predicts only the root's planar path and counts a step as crashed when that point lies
within `body_radius` of an obstacle; navigation counts a collision when any link touches one in
pybullet. Each control step, every link's collision AABB (world frame, Y up) is taken and the
horizontal distance from the root to its farthest corner recorded: overall, across the heading
(lateral: what passing an obstacle side-on needs) and along it (forward). AABB corners of rotated
capsules lie up to a few cm outside the surface, so the figures are upper bounds by that much.
Reported per command: mean, 95th percentile and max over steps of each reach.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pybullet as pb


def reaches(env, body: int, yaw: float) -> tuple[float, float, float]:
    """(overall, lateral, forward) horizontal reach of the body from its root this step [m];
    yaw: the planar heading (CCW from +X)."""
    c = env.client
    pos, _ = pb.getBasePositionAndOrientation(body, physicsClientId=c)
    f = np.array([math.cos(yaw), math.sin(yaw)])  # heading in the planar frame (X, Y = -z)
    lat = np.array([-f[1], f[0]])
    best = np.zeros(3)
    for j in range(-1, pb.getNumJoints(body, physicsClientId=c)):
        lo, hi = pb.getAABB(body, j, physicsClientId=c)
        for x in (lo[0], hi[0]):
            for z in (lo[2], hi[2]):
                d = np.array([x - pos[0], -(z - pos[2])])  # planar frame: X = x, Y = -z
                best = np.maximum(best, [float(np.hypot(*d)), abs(float(d @ lat)), abs(float(d @ f))])
    return float(best[0]), float(best[1]), float(best[2])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, help="imitate checkpoint file or artifact folder")
    ap.add_argument("--commands", type=float, nargs="+", default=[-1.5, -1.0, 0.0, 1.0, 1.5])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=3000)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()

    from dishctl.rl.checkpoint import load_policy
    from tools.command_switching import _env_for

    env, d = _env_for(a.policy)
    pol = load_policy(a.policy)
    w = [float(x) for x in d["command_weights"]]
    body = int(env.humanoid)
    rng = np.random.default_rng(a.seed)
    out: dict = {"policy": a.policy, "samples": int(d["samples"]), "commands": {}}
    print(f"policy {a.policy}: {d['samples']:,} samples; {a.episodes} episodes x {a.seconds:.0f} s per h, mean action")
    print("| h | reach overall mean / p95 / max [m] | lateral mean / p95 / max | forward mean / p95 / max | falls |")
    print("|---|---|---|---|---|")
    allr = []
    for h in a.commands:
        task = int(np.argmin([abs(h - x) for x in w]))
        R, falls = [], 0
        for e in range(a.episodes):
            s, info = env.reset(seed=a.seed + e, options={"task": task, "h": np.array([h]), "phase": float(rng.uniform())})
            for _ in range(int(round(a.seconds / env.dt))):
                s, _, term, trunc, info = env.step(pol.act(s, np.array([h])))
                R.append(reaches(env, body, float(info["planar_pose"][2])))
                if term or trunc:
                    falls += int(bool(info["fell"]))
                    break
        R = np.asarray(R)
        allr.append(R)
        stats = {name: [float(R[:, i].mean()), float(np.percentile(R[:, i], 95)), float(R[:, i].max())]
                 for i, name in enumerate(("overall", "lateral", "forward"))}
        out["commands"][str(h)] = {**stats, "falls": falls, "steps": len(R)}
        print(f"| {h:+.1f} | " + " | ".join(" / ".join(f"{v:.3f}" for v in stats[n]) for n in ("overall", "lateral", "forward"))
              + f" | {falls}/{a.episodes} |")
    R = np.concatenate(allr)
    out["all"] = {"overall_p95": float(np.percentile(R[:, 0], 95)), "lateral_p95": float(np.percentile(R[:, 1], 95)),
                  "forward_p95": float(np.percentile(R[:, 2], 95)), "overall_mean": float(R[:, 0].mean())}
    print(f"all commands: overall reach mean {out['all']['overall_mean']:.3f} m, p95 {out['all']['overall_p95']:.3f}; "
          f"lateral p95 {out['all']['lateral_p95']:.3f}; forward p95 {out['all']['forward_p95']:.3f}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
    env.close()


if __name__ == "__main__":
    main()
