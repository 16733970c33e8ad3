"""Does the internal model steer, and where does its long-horizon error come from?

    .venv/bin/python -m tools.latent_command_response reference/iter-1/fit-latent-dish \
        [--rollouts reference/iter-1/collect-rollouts] [--episodes 0,2,31] [--checkpoint train_state.pt]

On the held-out episodes of the fit (its manifest's `extra.held_out_episodes`, or --episodes) of the
rollouts it was fitted on (or --rollouts), three measurements of a model the way the planner uses
it (the state inferred from the last 10 frames, 32 particles, model noise on):

1. open-loop yaw rate under a constant h for 5 s, from 3 starts per episode (a model that steers
   orders it by h like the walker: about +55 / -3 / -43 deg/s at h = -1 / 0 / +1);
2. the open-loop root error after 5 s under the *recorded* commands (`dishctl.latent.quality`),
   split by the mean command of the horizon, with the model's mean yaw rate beside the recorded
   one: a constant offset between them is a drift of the prior, a ratio is a gain error; and the
   model's mean yaw rate per start against the best law linear in the mean command (the part of
   the turn that h explains; what is left depends on the walker's state at the start);
3. for a DISH model, the posterior control u of the APIAE filter on held-out windows (the
   inference net's feed-forward controls after the R-1 adaptations plus the weighted noise), by
   the window's mean command: u ~ 0 means the prior alone explains the data; u growing with h
   means the prior under-responds to the command and the posterior supplies the rest.
`--checkpoint` loads the weights of a running fit's train_state.pt into the artifact's model.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from dishctl.latent.quality import open_loop_root_error, open_loop_root_motion
from dishctl.latent.rollouts import read_episodes, read_windows
from dishctl.latent.train import root_path, step_rows
from dishctl.store import ArtifactStore
from stages._inputs import load_internal_model

BINS = (("h<-0.5", -np.inf, -0.5), ("|h|<0.5", -0.5, 0.5), ("h>0.5", 0.5, np.inf))


def command_response(model, episodes, hs=(-1.5, -1.0, 0.0, 1.0, 1.5), n=32, seconds=5.0, seed=0):
    """Mean decoded yaw rate [deg/s] over `seconds` of open loop under each constant h."""
    gen = torch.Generator().manual_seed(seed)
    out = {}
    for hc in hs:
        ys = []
        for ep in episodes:
            for t0 in (9, 60, 120):
                if t0 >= len(ep):
                    continue
                x_hist = torch.as_tensor(ep.x[t0 - 9:t0 + 1])
                h_hist = torch.as_tensor(ep.h[t0 - 9:t0 + 1], dtype=torch.float32)
                with torch.no_grad():
                    s = model.initial_state(x_hist, n, gen, h_hist=h_hist)
                    for _ in range(int(round(seconds / model.dt))):
                        ys.append(model.root_motion(s)[:, 2].mean().item())
                        noise = torch.randn(n, model.n_noise, generator=gen) if model.n_noise else None
                        s = model.step(s, torch.full((n, 1), hc), noise)
        out[hc] = float(np.degrees(np.mean(ys)))
    return out


def error_by_command(model, episodes, K=10, S=50, n=32, hop=10, seed=0):
    """Rows (mean h, 5 s error [m], model yaw rate, recorded yaw rate [deg/s]) per start."""
    gen = torch.Generator().manual_seed(seed)
    idx, sign = np.asarray(model.meta.root_motion_index), np.asarray(model.meta.root_motion_sign)
    rows = []
    for ep in episodes:
        for t0 in range(K - 1, len(ep) - S - 1, hop):
            rm = step_rows(open_loop_root_motion(model, ep, t0, K, S, n, gen), model.meta.step_motion)  # (S, n, 3)
            pose = root_path(rm, model.dt, np.repeat(ep.pose[t0][None], n, 0), after_step=model.meta.step_motion)
            rec = step_rows(ep.x[t0:t0 + S + 1][:, idx] * sign, model.meta.step_motion).astype(np.float64)
            err = float(np.linalg.norm(pose[S, :, :2].mean(0) - ep.pose[t0 + S, :2]))
            rows.append((float(ep.h[t0:t0 + S].mean()), err, float(np.degrees(rm[:, :, 2].mean())),
                         float(np.degrees(rec[:, 2].mean()))))
    return np.array(rows)


def yaw_against_a_command_law(r: np.ndarray) -> str:
    """How well the model predicts the recorded mean yaw rate over the 5 s of each start, against
    the best law linear in the mean command (what a model that knew only h could do): the part of
    the walker's turn a command explains, and the part that depends on its state at the start."""
    h, _, ym, yr = r.T
    A = np.c_[h, np.ones_like(h)]
    coef = np.linalg.lstsq(A, yr, rcond=None)[0]
    law = A @ coef
    rms = lambda d: float(np.sqrt(np.mean(d ** 2)))  # noqa: E731
    return (f"mean yaw rate over 5 s per start: recorded std {yr.std():.1f} deg/s; the best law in the mean "
            f"command ({coef[0]:+.1f} deg/s per unit h, {coef[1]:+.1f}) misses it by {rms(yr - law):.1f} rms; "
            f"the model by {rms(ym - yr):.1f} rms (correlation {np.corrcoef(ym, yr)[0, 1]:.2f})")


@torch.no_grad()
def posterior_control(model, windows, seed=0, max_windows=600):
    """(mean h, mean posterior control u) per held-out window of a DISH model."""
    sel = np.arange(len(windows))[:: max(1, len(windows) // max_windows)][:max_windows]
    xn = model.normalise(torch.as_tensor(windows.x[sel]))
    h = torch.as_tensor(windows.h[sel], dtype=torch.float32)
    res = model.elbo_normalised(xn, h, torch.Generator().manual_seed(seed))  # the R passes of the objective
    alpha = res.last.logw.exp()[..., None, None]
    u = res.uff + (alpha * res.last.dw).sum(1) / model.noise_dt  # (B, K-1, n_u)
    return h.mean((1, 2)).numpy(), u.mean((1, 2)).numpy(), float(u.pow(2).mean().sqrt())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("artifact", help="fit-latent artifact id, e.g. reference/iter-1/fit-latent-dish")
    ap.add_argument("--rollouts", default=None, help="collect-rollouts artifact id (default: the fit's)")
    ap.add_argument("--episodes", default=None, help="comma-separated episode indices (default: the fit's held-out)")
    ap.add_argument("--checkpoint", default=None, help="a running fit's train_state.pt to load into the model")
    ap.add_argument("--noise-dt", type=float, default=None, help="that fit's apiae.noise_dt, if not the artifact's")
    ap.add_argument("--artifacts", default="artifacts")
    args = ap.parse_args()
    torch.set_num_threads(1)
    st = ArtifactStore(args.artifacts)
    art = st.get(args.artifact)
    model = load_internal_model(art, art.manifest["variant"], "cpu")
    if args.checkpoint:
        model.load_state_dict(torch.load(args.checkpoint, map_location="cpu", weights_only=True)["model"])
    if args.noise_dt is not None:
        model.noise_dt = float(args.noise_dt)
    roll = st.get(args.rollouts or art.manifest["extra"]["rollouts"])
    held = [int(e) for e in args.episodes.split(",")] if args.episodes else art.manifest["extra"]["held_out_episodes"]
    eps = read_episodes(roll.file("rollouts.h5"), held)
    print(f"{art.id} on {len(eps)} held-out episodes of {roll.id}")
    resp = command_response(model, eps)
    print("open-loop yaw under constant h [deg/s]: " + " / ".join(f"{v:+.1f}" for v in resp.values())
          + "  at h = " + " / ".join(f"{h:+g}" for h in resp))
    r = error_by_command(model, eps)
    print(f"5 s open-loop root error {r[:, 1].mean():.3f} m over {len(r)} starts; "
          f"{ {k: round(v, 3) for k, v in open_loop_root_error(model, eps, 10).items()} }")
    print(yaw_against_a_command_law(r))
    for name, lo, hi in BINS:
        s = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if s.any():
            print(f"  {name:8s} {s.sum():3d} starts: error {r[s, 1].mean():.3f} m, yaw rate model "
                  f"{r[s, 2].mean():+6.1f} vs recorded {r[s, 3].mean():+6.1f} deg/s")
    if hasattr(model, "inf"):
        ws = read_windows(roll.file("rollouts.h5"), K=model.cfg.K)
        hw = ws.subset(np.flatnonzero(np.isin(ws.episode, held)))
        hm, um, rms = posterior_control(model, hw)
        slope = float(np.polyfit(hm, um, 1)[0])
        print(f"posterior control u on {len(hm)} held-out windows: mean {um.mean():+.3f}, rms {rms:.3f}, "
              f"slope du/dh {slope:+.3f}")
        for name, lo, hi in BINS:
            s = (hm >= lo) & (hm < hi)
            if s.any():
                print(f"  {name:8s} {s.sum():3d} windows: u {um[s].mean():+.3f}")
    print(json.dumps({"response": resp, "err5": float(r[:, 1].mean())}))


if __name__ == "__main__":
    main()
