"""Why the walker is slower than its clips: cadence, stride and foot slip, against the clips and
against DeepMimic's own walk policy.

    .venv/bin/python -m tools.gait_pace --checkpoint artifacts/reference/iter-2/imitate/latest.pt \
        [--checkpoint <another imitate checkpoint> ...] [--episodes 3] [--seconds 10] [--no-deepmimic] [--physics-hz 1200]

Pace = stride length x cadence. For each clip this prints the clip's own cycle, displacement per
cycle and speed (from the motion file). For each policy (deterministic mean action, h = the task's
own command w^T t, random phases from --seed) on each task's clip it prints, over the episodes:

* speed: the root's horizontal path length per second (its sway included);
* chord: the root's horizontal displacement over one clip cycle, the mean over the whole cycles of the
  episodes: the progress that a time-indexed reference compares (ref-true), against the clip's own;
* period: the time between two touch-downs of the same foot (a gait cycle; the clips' is 1.233 s);
* stride: the horizontal distance between two touch-downs of the same foot;
* stance slip: the median horizontal speed of a foot while it touches the ground (0 = no slip);
* survival: seconds until the episode's end (a fall, which includes the env's root-rotation failure where the
  checkpoint's env has it on, or --seconds);
* reward and root term: the imitation reward per step and its root term (env.reward_terms) under the
  checkpoint's env, or with `--sync-every N` the reference re-placed every N cycles
  (`env.sync_every_cycles`): what a slower walker's lag costs it in the reward.

`--deepmimic` (default on) adds DeepMimic's own walk policy (pybullet's shipped humanoid3d_walk,
which ignores h) on its own clip `humanoid3d_walk.txt`: the pace a policy trained to convergence
with DeepMimic's reward reaches in this simulator (240 Hz physics, pybullet's port).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

FEET = (5, 11)  # right and left ankle links (dishctl.sim.layout.END_EFFECTORS)


def clip_pace(clip: str) -> dict[str, float]:
    """The clip's cycle [s], horizontal root displacement per cycle [m] (a stride: the chord) and speed
    [m/s] (its root's horizontal path length per second, as the walker's speed is measured)."""
    from dishctl.sim.clips import resolve_clip_path

    path = resolve_clip_path(clip)
    frames = np.asarray(json.loads(open(path).read())["Frames"], dtype=np.float64)
    cycle = float(frames[:-1, 0].sum())
    disp = float(np.hypot(frames[-1, 1] - frames[0, 1], frames[-1, 3] - frames[0, 3]))
    path_len = float(np.sum(np.hypot(np.diff(frames[:, 1]), np.diff(frames[:, 3]))))
    return {"cycle_s": cycle, "disp_m": disp, "speed": path_len / cycle}


def gait(env, act, task: int, episodes: int, seconds: float, seed: int, cycle_s: float) -> dict[str, float]:
    """Speed, chord per clip cycle, gait period, stride, stance slip and survival of `act` on task `task`
    (see module doc)."""
    import pybullet as pb

    speeds, chords, periods, strides, slips, survival, rewards, roots = [], [], [], [], [], [], [], []
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        obs, info = env.reset(seed=seed + e, options={"task": task, "phase": float(rng.random())})
        h = np.asarray(env.h, dtype=np.float32).reshape(-1)
        c, hum = env.client, env.humanoid
        down = {f: [] for f in FEET}
        was = {f: False for f in FEET}
        root = []
        n = int(round(seconds / env.dt))
        k = 0
        for k in range(n):
            obs, rew, term, _, info = env.step(act(obs, h))
            rewards.append(float(rew))
            roots.append(float(info["reward_terms"]["root"]))
            root.append(pb.getBasePositionAndOrientation(hum, physicsClientId=c)[0])
            for f in FEET:
                st = pb.getLinkState(hum, f, computeLinkVelocity=1, physicsClientId=c)
                touching = len(pb.getContactPoints(hum, env.plane, linkIndexA=f, physicsClientId=c)) > 0
                if touching:
                    slips.append(float(np.hypot(st[6][0], st[6][2])))
                    if not was[f]:
                        down[f].append((k * env.dt, st[0][0], st[0][2]))
                was[f] = touching
            if term:
                break
        r = np.asarray(root)
        survival.append((k + 1) * env.dt)
        speeds.append(float(np.sum(np.hypot(np.diff(r[:, 0]), np.diff(r[:, 2])))) / max(len(r) * env.dt, env.dt))
        m = int(round(cycle_s / env.dt))  # control steps of one clip cycle
        ends = r[::m]  # the root at whole cycles from the start
        if len(ends) > 1:
            chords += list(np.hypot(np.diff(ends[:, 0]), np.diff(ends[:, 2])))
        for f in FEET:
            d = np.asarray(down[f])
            if len(d) > 2:
                periods += list(np.diff(d[:, 0]))
                strides += list(np.hypot(np.diff(d[:, 1]), np.diff(d[:, 2])))
    return {"speed": float(np.mean(speeds)), "chord_m": float(np.mean(chords)) if chords else float("nan"),
            "period_s": float(np.median(periods)) if periods else float("nan"),
            "stride_m": float(np.median(strides)) if strides else float("nan"),
            "stance_slip": float(np.median(slips)) if slips else float("nan"), "survival_s": float(np.mean(survival)),
            "reward": float(np.mean(rewards)), "root_term": float(np.mean(roots))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", action="append", default=[], help="imitate checkpoint (repeatable)")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--deepmimic", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--sync-every", type=int, default=None, help="env.sync_every_cycles for every policy (default: the checkpoint's)")
    ap.add_argument("--physics-hz", type=int, default=None, help="env.physics_hz for every policy (default: the checkpoint's; "
                    "DeepMimic's own: 240; the paper and DeepMimic's paper simulated at 1200)")
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from dishctl.rl.checkpoint import load_checkpoint, load_policy
    from dishctl.sim.config import EnvConfig
    from dishctl.sim.env import HumanoidImitationEnv

    rows = []
    runs = []
    for ck in args.checkpoint:
        d = load_checkpoint(ck)
        cfg = EnvConfig(**json.loads(d["env"]["config"]))
        pol = load_policy(ck)
        runs.append((ck, cfg, pol.act, range(cfg.n_tasks)))
    if args.deepmimic:
        from dishctl.rl import deepmimic

        dm = deepmimic.load_actor()
        runs.append(("deepmimic:humanoid3d_walk", EnvConfig(clips=["humanoid3d_walk.txt"], task_h=[[0.0]]),
                     lambda s, h: dm.act(s), range(1)))
    print(f"{'policy':<46} {'clip':<26} {'clip m/s':>8} {'clip m/cycle':>12} {'speed':>6} {'/clip':>6} "
          f"{'chord':>6} {'/clip':>6} {'period':>6} {'stride':>6} {'/clip':>6} {'slip':>6} {'surv s':>6} {'reward':>6} {'root':>6}")
    for name, cfg, act, tasks in runs:
        upd = {"episode_seconds": max(cfg.episode_seconds, args.seconds + 1)}
        if args.sync_every is not None:
            upd["sync_every_cycles"] = args.sync_every
        if args.physics_hz is not None:
            upd["physics_hz"] = args.physics_hz
        env = HumanoidImitationEnv(EnvConfig(**{**cfg.model_dump(), **upd}))
        try:
            for t in tasks:
                clip = cfg.clips[t]
                cp = clip_pace(clip)
                g = gait(env, act, t, args.episodes, args.seconds, args.seed, cp["cycle_s"])
                row = {"policy": name, "clip": clip, **{f"clip_{k}": v for k, v in cp.items()}, **g,
                       "speed_ratio": g["speed"] / cp["speed"], "chord_ratio": g["chord_m"] / cp["disp_m"], "stride_ratio": g["stride_m"] / cp["disp_m"]}
                rows.append(row)
                print(f"{name[-46:]:<46} {clip[-26:]:<26} {cp['speed']:8.3f} {cp['disp_m']:12.3f} {g['speed']:6.3f} "
                      f"{row['speed_ratio']:6.3f} {g['chord_m']:6.3f} {row['chord_ratio']:6.3f} {g['period_s']:6.3f} {g['stride_m']:6.3f} {row['stride_ratio']:6.3f} "
                      f"{g['stance_slip']:6.3f} {g['survival_s']:6.2f} {g['reward']:6.3f} {g['root_term']:6.3f}", flush=True)
        finally:
            env.close()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
