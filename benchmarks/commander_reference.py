"""Which reference the command planner of DISH iteration 2 follows: the env's placement of the
task clip or the clip placed on the character's present pose (`CommandPlannerConfig.reference`).

    nice -n 19 .venv/bin/python benchmarks/commander_reference.py [--policy PATH] [--model PATH]
        [--tasks 0,1,2] [--seeds 3] [--seconds 20] [--modes env,synced,walker] [--out results.json]

For each task and seed, one env runs the policy without exploration noise for --seconds, its h
planned at 1 Hz by `TaskPathCommander` exactly as in iteration-2 sampling, once per reference mode,
side by side on the same seeds. Reported per mode and task: plan-ref RMS [m] (each plan's mean
path against the path it was asked to follow), the planned h (mean, std, share of the steps at
the +-u_bound clamp, sign changes per second), the character's yaw rate against the clip's, the
largest root-rotation error against the env's reference, and falls. Defaults use the shipped
reference artifacts (read-only): artifacts/reference/iter-1/imitate, iter-1/fit-latent-dish.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default="artifacts/reference/iter-1/imitate/latest.pt")
    ap.add_argument("--model", default="artifacts/reference/iter-1/fit-latent-dish/model.pt")
    ap.add_argument("--tasks", default="0,1,2")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--modes", default="env,synced,walker")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from dishctl.config import RunConfig
    from dishctl.configio import load_config
    from dishctl.planning.commander import CommandPlannerSpec, TaskPathCommander
    from dishctl.planning.config import CommandPlannerConfig
    from dishctl.rl.playback import load_policy
    from stages._inputs import make_env

    cfg = load_config(RunConfig, "configs/humanoid.yaml")
    env = make_env(cfg, a.seconds)
    act = load_policy(a.policy)
    steps = int(round(a.seconds / env.dt))
    out: dict = {"policy": a.policy, "model": a.model, "seconds": a.seconds, "seeds": a.seeds, "rows": []}
    for task in (int(t) for t in a.tasks.split(",")):
        clip = env.references[task]
        ys = np.unwrap([clip.planar_pose(t, None)[2] for t in np.arange(0.0, 10.0, 0.1)])
        clip_rate = float(np.degrees((ys[-1] - ys[0]) / 9.9))
        for mode in a.modes.split(","):
            pc = CommandPlannerConfig(reference=mode)
            cmd = TaskPathCommander(CommandPlannerSpec.from_file(a.model, pc), 1, env.dt, seed=0)
            hs_all, rates, rot, falls = [], [], [], 0
            for seed in range(a.seeds):
                obs, info = env.reset(seed=seed, options={"task": task})
                h = cmd.start(0, env, info)
                env.set_command(h)
                yaw, hs = [info["planar_pose"][2]], []
                for _ in range(steps):
                    obs, _, term, _, info = env.step(act(obs, h))
                    hs.append(float(h[0]))
                    yaw.append(info["planar_pose"][2])
                    rot.append(float(info["root_rot_err"]))
                    if term:
                        falls += 1
                        break
                    nh = cmd.after_step(0, env, info, h)
                    if nh is not None:
                        h = nh
                        env.set_command(h)
                y = np.unwrap(yaw)
                rates.append(float(np.degrees((y[-1] - y[0]) / (len(hs) * env.dt))))
                hs_all.append(np.array(hs))
            H = np.concatenate(hs_all)
            flips = sum(int(np.sum(np.diff(np.sign(x)) != 0)) for x in hs_all) / (len(H) * env.dt)
            bound = pc.planner.u_bound or np.inf
            row = {"task": task, "reference": mode, "plan_ref_rms": cmd.plan_ref_rms(), "h_mean": float(H.mean()),
                   "h_std": float(H.std()), "h_at_bound": float(np.mean(np.abs(H) >= 0.99 * bound)),
                   "h_sign_changes_per_s": flips, "yaw_rate": float(np.mean(rates)), "clip_yaw_rate": clip_rate,
                   "max_root_rot_err_deg": float(np.degrees(max(rot))), "falls": falls, "episodes": a.seeds}
            out["rows"].append(row)
            print(f"task {task} reference={mode:6s} plan-ref {row['plan_ref_rms']:.2f} m  h {row['h_mean']:+.2f} "
                  f"± {row['h_std']:.2f} (at bound {row['h_at_bound']:.0%}, sign changes {flips:.2f}/s)  yaw "
                  f"{row['yaw_rate']:+.1f} deg/s (clip {clip_rate:+.1f})  max root-rot err "
                  f"{row['max_root_rot_err_deg']:.0f} deg  falls {falls}/{a.seeds}", flush=True)
    env.close()
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=2)
    return out


if __name__ == "__main__":
    main()
