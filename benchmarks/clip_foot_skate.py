"""Is the straight clip's stride reachable by a character that does not slip? The clips' own gait,
measured the way `benchmarks/gait_pace.py` measures the walker's.

    PYTHONPATH=. .venv/bin/python benchmarks/clip_foot_skate.py [--clip walker/0walk_forward.txt ...] \
        [--cycles 4] [--hz 480] [--touch-cm 1.0] [--json out.json]

The reference motion (`dishctl.sim.kinematics.ReferenceMotion`, looped with the cycle transforms the
env uses) is replayed kinematically on the humanoid in a pybullet DIRECT client, no physics. Each foot
is its collision box (ankle links 5 and 11); over --cycles cycles this prints, per cycle:

* chord: the root's horizontal displacement over one cycle (gait_pace's `clip m/cycle`);
* stride: the horizontal distance between two touch-downs of the same foot (its lowest corner coming
  down through --touch-cm above the ground, up again at 3x): the walker's `stride` in gait_pace;
* contact travel: the horizontal path of the contact point, the lowest corner of the two feet at each
  frame, followed to the next frame (0 for a clip whose feet roll and pivot without sliding);
* pinned chord: the root's displacement over a cycle if that contact point were held still (the
  root's motion minus the contact point's, integrated): how far a character that copies the clip's
  poses exactly and does not slip gets per cycle; "/chord" is its share of the clip's.

A pinned chord well below the chord means the clip's pace needs sliding feet, which a walker that
does not slip (gait_pace's stance slip is 5-20 mm/s) cannot copy; near 1, the clip's pace is
reachable with its own poses.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

FEET = (5, 11)  # right and left ankle links (dishctl.sim.layout.END_EFFECTORS)
FOOT_BOX = np.array([0.177, 0.055, 0.09])  # the feet's collision box, full extents [m] (checked in replay)
_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
CLIPS = ("walker/turn_left1.txt", "walker/0walk_forward.txt", "walker/turn_right1.txt", "humanoid3d_walk.txt")


def _corners(pos, orn) -> np.ndarray:
    """(8, 3) world corners of a foot's collision box centred on its COM frame (pos, orn)."""
    import pybullet as pb

    R = np.asarray(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
    return np.asarray(pos) + (_BOX_CORNERS * (0.5 * FOOT_BOX)) @ R.T


def replay(clip: str, cycles: int, hz: float):
    """(times (T,), root xz (T, 2), foot corners (T, 2, 8, 3), cycle [s]) of the looped clip."""
    import pybullet as pb

    from dishctl.sim.clips import resolve_clip_path
    from dishctl.sim.kinematics import ReferenceMotion, load_humanoid, set_pose

    ref = ReferenceMotion(str(resolve_clip_path(clip)))
    c = pb.connect(pb.DIRECT)
    try:
        body = load_humanoid(c)
        for f in FEET:  # the box this module assumes, centred on the link's COM frame
            shape = pb.getCollisionShapeData(body, f, physicsClientId=c)[0]
            assert np.allclose(shape[3], FOOT_BOX) and np.allclose(shape[5], 0.0), shape
        ts = np.arange(0.0, cycles * ref.cycle_time + 0.5 / hz, 1.0 / hz)
        root, corners = [], []
        for t in ts:
            fr = ref.frame(float(t))
            set_pose(c, body, fr.root_pos, fr.root_orn, fr.joints, [0, 0, 0], [0, 0, 0], np.zeros(28))
            root.append((fr.root_pos[0], fr.root_pos[2]))
            corners.append([_corners(*pb.getLinkState(body, f, computeForwardKinematics=1, physicsClientId=c)[:2]) for f in FEET])
        return ts, np.asarray(root), np.asarray(corners), ref.cycle_time
    finally:
        pb.disconnect(c)


def clip_gait(clip: str, cycles: int, hz: float, touch_m: float) -> dict[str, float]:
    ts, root, corners, cycle = replay(clip, cycles, hz)
    y = corners[..., 1]  # (T, 2, 8) corner heights
    ground = y.min()
    per_cycle = int(round(cycle * hz))
    # the contact point: the lowest corner of the two feet at each frame, followed to the next frame
    T = len(ts)
    flat = y.reshape(T, -1).argmin(1)
    xz = corners[..., [0, 2]].reshape(T, -1, 2)
    d_contact = xz[1:][np.arange(T - 1), flat[:-1]] - xz[:-1][np.arange(T - 1), flat[:-1]]
    d_root = np.diff(root, axis=0)
    chords, pinned, skate = [], [], []
    for k in range(cycles):
        s = slice(k * per_cycle, (k + 1) * per_cycle)
        chords.append(float(np.hypot(*d_root[s].sum(0))))
        pinned.append(float(np.hypot(*(d_root[s] - d_contact[s]).sum(0))))
        skate.append(float(np.sum(np.hypot(*d_contact[s].T))))
    # touch-downs of each foot: its lowest corner coming down through touch_m (hysteresis: up at 3x)
    strides = []
    for i in range(len(FEET)):
        low = y[:, i].min(1)
        td, down = [], bool(low[0] < ground + touch_m)
        for k in range(1, T):
            if not down and low[k] < ground + touch_m:
                down = True
                td.append(k)
            elif down and low[k] > ground + 3 * touch_m:
                down = False
        ank = corners[:, i].mean(1)[:, [0, 2]]
        strides += list(np.hypot(*np.diff(ank[td], axis=0).T))
    chord = float(np.mean(chords))
    return {
        "clip": clip,
        "cycle_s": cycle,
        "chord_m": chord,
        "stride_m": float(np.median(strides)) if strides else float("nan"),
        "contact_travel_m": float(np.mean(skate)),
        "pinned_chord_m": float(np.mean(pinned)),
        "pinned_ratio": float(np.mean(pinned)) / chord,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", action="append", default=None, help=f"clip (repeatable; default {', '.join(CLIPS)})")
    ap.add_argument("--cycles", type=int, default=4)
    ap.add_argument("--hz", type=float, default=480.0)
    ap.add_argument("--touch-cm", type=float, default=1.0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rows = []
    print(f"{'clip':<26} {'cycle s':>7} {'chord/cyc':>9} {'stride':>7} {'contact travel':>14} {'pinned':>7} {'/chord':>6}")
    for clip in args.clip or CLIPS:
        r = clip_gait(clip, args.cycles, args.hz, args.touch_cm / 100.0)
        rows.append(r)
        print(
            f"{clip[-26:]:<26} {r['cycle_s']:7.3f} {r['chord_m']:9.3f} {r['stride_m']:7.3f} "
            f"{r['contact_travel_m']:14.3f} {r['pinned_chord_m']:7.3f} {r['pinned_ratio']:6.2f}",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
