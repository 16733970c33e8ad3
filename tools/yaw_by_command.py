"""Does the command steer? Mean yaw rate and survival under h = -1, 0, +1 for an imitate checkpoint.

    .venv/bin/python -m tools.yaw_by_command --checkpoint runs/imitate_long/latest.pt \
        [--episodes 10] [--seconds 10] [--reference straight|paired] [--baseline]

--reference straight: every episode starts from the straight clip's reference state, so any yaw
difference comes from h alone; paired: h = -1 / 0 / +1 use the left / straight / right clips.
--baseline also runs DeepMimic's walk policy (which ignores h) as the no-steering reference.
Left turn = positive yaw rate (DESIGN conventions), so a working policy gives yaw(-1) > yaw(0) > yaw(+1)
for the paper's w = [-1, 0, 1] (task 0 = left has h = -1).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from dishctl.rl.checkpoint import load_checkpoint, load_policy
from dishctl.rl.evaluate import summarize, yaw_by_command


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--reference", choices=["straight", "paired"], default="straight")
    ap.add_argument("--commands", default="-1,0,1")
    ap.add_argument("--baseline", action="store_true")
    ap.add_argument("--seed", type=int, default=1000)
    args = ap.parse_args()
    torch.set_num_threads(1)

    from dishctl.sim.config import EnvConfig
    from dishctl.sim.env import HumanoidImitationEnv

    d = load_checkpoint(args.checkpoint)
    env = HumanoidImitationEnv(EnvConfig(**json.loads(d["env"]["config"])))
    pol = load_policy(args.checkpoint)
    w = pol.command_weights
    commands = [float(c) for c in args.commands.split(",")]
    task_of = (lambda h: 1) if args.reference == "straight" else (lambda h: int(np.argmin([abs(h - x) for x in w])))
    print(f"checkpoint {args.checkpoint}: iteration {d['iteration']}, samples {d['samples']}; "
          f"reference={args.reference}, {args.episodes} episodes x {args.seconds:.0f} s, deterministic mean action")
    policies = [("learned", pol.act)]
    if args.baseline:
        from dishctl.rl import deepmimic

        dm = deepmimic.load_actor()
        policies.append(("deepmimic_walk", lambda s, h: dm.act(s)))
    for name, act in policies:
        rows = yaw_by_command(env, act, commands, task_of, args.episodes, args.seconds, args.seed)
        print(f"{name}:")
        print(f"  {'h':>5} {'yaw [deg/s]':>12} {'+-std':>7} {'survival [s]':>13} {'fall frac':>9} {'rew/step':>9} {'speed':>6}")
        for r in summarize(rows):
            print(f"  {r['h']:5.1f} {r['yaw_deg_s_mean']:12.2f} {np.degrees(r['yaw_rate_std']):7.2f} "
                  f"{r['survival_s_mean']:13.2f} {r['fall_frac']:9.2f} {r['reward_per_step']:9.3f} {r['speed_mean']:6.2f}")
    env.close()


if __name__ == "__main__":
    main()
