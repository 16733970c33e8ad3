"""How far does integrating the *recorded* root motion land from the recorded path? (the floor of the
open-loop root error and of plan-true that no internal model can beat under a given feature set)

    PYTHONPATH=. .venv/bin/python benchmarks/root_motion_floor.py artifacts/reference/iter-2/collect-rollouts/rollouts.h5 \
        [--episodes 40] [--seconds 5] [--seed 0]

From starts every second of randomly chosen episodes, the planar root path is integrated over the
horizon from the start's recorded pose in several ways and compared with the recorded poses:
- `sampled 10 Hz, before the step`: the file's root-motion columns at the model frames, integrated
  as `dishctl.latent.quality` does for 'vel90' (heading rotated before the step);
- `sampled 10 Hz, after the step`: the same samples in the particle planner's order (each model
  step's motion read at its end, the heading updated first);
- `sampled 30 Hz`: the columns at every control step (what a model at the control rate would see);
- `sampled 10 Hz, recorded heading`: the position integrated with the recorded yaw instead of the
  integrated yaw rate (what is left of the floor once the heading is exact);
- `step means 10 Hz`: `dishctl.sim.features.step_root_motion` of consecutive recorded model-frame
  poses, after the step (the 'vel90_step' columns; exact up to round-off).
Each line gives the mean position error at 1 s and at the horizon, and the RMS over the horizon's
steps (how plan-true, an RMS over a plan's 5 s, would read a perfect model), plus the heading error
at the horizon. For a 'vel90_step' file the first two rows are the step means themselves.
"""

from __future__ import annotations

import argparse

import h5py
import numpy as np

from dishctl.latent.train import root_path
from dishctl.sim.features import step_root_motion


def integrate(rm: np.ndarray, dt: float, pose0: np.ndarray, after: bool) -> np.ndarray:
    """(S, 3) root motion -> (S, 3) poses after each step (`root_path`, one path)."""
    return root_path(rm[:, None], dt, pose0[None], after_step=after)[1:, 0]


def with_recorded_heading(rm: np.ndarray, dt: float, pose0: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(S, 3) root motion -> (S, 3) poses, the position stepped with the recorded heading yaw (S,)
    at each step's start (yaw[-1] of step 0 = pose0's) instead of the integrated yaw rate."""
    heading = np.concatenate([[pose0[2]], yaw[:-1]])
    c, s = np.cos(heading), np.sin(heading)
    d = np.stack([c * rm[:, 0] - s * rm[:, 1], s * rm[:, 0] + c * rm[:, 1]], 1) * dt
    return np.column_stack([pose0[:2] + np.cumsum(d, 0), yaw])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rollouts", help="a collect-rollouts rollouts.h5")
    ap.add_argument("--episodes", type=int, default=40, help="episodes drawn at random")
    ap.add_argument("--seconds", type=float, default=5.0, help="horizon [s]")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with h5py.File(args.rollouts, "r") as f:
        idx, sign = f.attrs["root_motion_index"], f.attrs["root_motion_sign"]
        stride, cdt, fs = int(f.attrs["stride"]), float(f.attrs["control_dt"]), str(f.attrs["feature_set"])
        start, length = f["episodes/start"][:], f["episodes/length"][:]
        x, pose = f["steps/x"], f["steps/pose"]
        dt = stride * cdt
        H = int(round(args.seconds / dt))
        k1 = int(round(1.0 / dt)) - 1
        rng = np.random.default_rng(args.seed)
        names = ["sampled 10 Hz, before the step", "sampled 10 Hz, after the step", "sampled 30 Hz",
                 "sampled 10 Hz, recorded heading", "step means 10 Hz"]
        res: dict[str, list[tuple[float, float, float, float]]] = {n: [] for n in names}
        for e in rng.choice(len(start), min(args.episodes, len(start)), replace=False):
            s0, L = int(start[e]), int(length[e])
            if L < (H + 2) * stride:
                continue
            X = (x[s0:s0 + L][:, idx] * sign).astype(np.float64)
            P = pose[s0:s0 + L].astype(np.float64)
            yaw_u = np.unwrap(P[:, 2])
            for t0 in range(0, L - (H + 1) * stride - 1, int(round(1.0 / cdt))):
                fr = np.arange(t0, t0 + (H + 1) * stride, stride)  # model frames t0 .. t0 + H
                truth = P[fr[1:]]
                step = np.array([step_root_motion(P[fr[k]], P[fr[k + 1]], dt) for k in range(H)])
                paths = {
                    names[0]: integrate(X[fr[:-1]], dt, P[t0], after=False),
                    names[1]: integrate(X[fr[1:]], dt, P[t0], after=True),
                    names[2]: integrate(X[t0:t0 + H * stride], cdt, P[t0], after=False)[stride - 1::stride],
                    names[3]: with_recorded_heading(X[fr[:-1]], dt, P[t0], yaw_u[fr[1:]]),
                    names[4]: integrate(step, dt, P[t0], after=True),
                }
                for n, p in paths.items():
                    d = np.linalg.norm(p[:, :2] - truth[:, :2], axis=1)
                    dh = abs(float(np.angle(np.exp(1j * (p[-1, 2] - truth[-1, 2])))))
                    res[n].append((float(d[k1]), float(d[-1]), float(np.sqrt(np.mean(d ** 2))), np.degrees(dh)))
    n_starts = len(res[names[0]])
    print(f"{args.rollouts} (feature set {fs!r}): {n_starts} starts, horizon {args.seconds:g} s, dt {dt:g} s")
    print(f"| integration | error at 1 s [m] | error at {args.seconds:g} s [m] | RMS over the {args.seconds:g} s [m] | heading error at {args.seconds:g} s [deg] |")
    print("|---|---|---|---|---|")
    for n in names:
        a = np.array(res[n])
        print(f"| {n} | {a[:, 0].mean():.3f} | {a[:, 1].mean():.3f} | {a[:, 2].mean():.3f} | {a[:, 3].mean():.1f} |")


if __name__ == "__main__":
    main()
