"""How far can a DISH prior's dynamics alone be fitted to the root path 5 s ahead?

    PYTHONPATH=. .venv/bin/python benchmarks/latent_path_probe.py reference/iter-1/fit-latent-dish \
        [--steps 1000] [--lr 1e-3] [--threads 2] [--save probe.pt]

A probe, not a fit: it asks whether DISH's long-horizon error (issue 12: 1.02 m at 5 s against
shs' 0.42 m) is the ELBO's choice of dynamics or a limit of the state the model infers.

1. From every start (every 0.5 s) of the fit's *training* episodes, the state is inferred as the
   planner infers it (`initial_state`: the last 10 frames and their commands, 8 particles), with
   the model as fitted. These particles are then held fixed.
2. Only the latent SDE's drift and command gain (`model.dyn`) are trained, by Adam on minibatches of
   256 starts. The loss is the squared distance between the particle-mean planar root position and the
   recorded one at every step of 5 s, with the prior rolled out without noise under the recorded
   commands and the decoded root motion integrated as `dishctl.latent.quality` integrates it (the
   heading before the step). The decoder and the inference net are left as they are, so the
   reconstruction does not change.
3. Before and after, on the *held-out* episodes: `open_loop_root_error` (the fit-latent metric: state
   re-inferred with the changed prior, 32 particles, noise on) and the held-out ELBO on every n-th
   window (about 256 windows, R = 4, seed 0).

If the probe cannot bring the held-out 5 s error near shs', nor keep the ELBO while it tries, then
the 3-D state inferred from 1 s of frames does not carry what the 5 s path needs. Then no
reweighting of the ELBO closes the gap.

`--train dyn+inf` asks the next question: can a 3-D state carry it when the inference is trained
for the path too? The state then comes from a differentiable inference instead of the particle
filter: the inference net's q0 mean at the first of the 10 frames, stepped through them under the
recorded commands plus its feed-forward controls. The inference net and the dynamics are trained
together. The held-out 5 s error is then also measured with that inference ("det."), before and after.

`--elbo-weight w` (with `--train dyn+inf`) adds w times minus the APIAE ELBO of 64 training windows
per step, and trains the decoder too. It is a joint objective, path loss plus the ELBO: can both be
held at once?
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from dishctl.latent import pathloss
from dishctl.latent.quality import open_loop_root_error
from dishctl.latent.rollouts import read_attrs, read_episodes, read_windows
from dishctl.store import ArtifactStore
from stages._inputs import load_internal_model

K, S, N_PART, HOP, BATCH = 10, 50, 8, 5, 256


def start_grid(episodes):
    """Every start t0 (every HOP steps, S steps left): the K frames ending at t0 (M, K, n_x), the
    commands applied at them (M, K, n_h; the last is unused by the inference), the recorded
    commands of the next S steps (M, S, n_h), the pose at t0 (M, 3) and the recorded positions
    (M, S+1, 2)."""
    xh, hh, hs, p0, truth = [], [], [], [], []
    for ep in episodes:
        for t0 in range(K - 1, len(ep) - S - 1, HOP):
            xh.append(torch.as_tensor(ep.x[t0 - K + 1:t0 + 1], dtype=torch.float32))
            hh.append(torch.as_tensor(np.concatenate([ep.h[t0 - K + 1:t0], ep.h[t0:t0 + 1]]), dtype=torch.float32))
            hs.append(torch.as_tensor(ep.h[t0:t0 + S], dtype=torch.float32))
            p0.append(torch.as_tensor(ep.pose[t0], dtype=torch.float32))
            truth.append(torch.as_tensor(ep.pose[t0:t0 + S + 1, :2], dtype=torch.float32))
    return tuple(torch.stack(v) for v in (xh, hh, hs, p0, truth))


def pf_states(model, xh, hh, gen):
    """(M, N_PART, n_z): the particle filter's inferred particles at every start, as the planner infers."""
    with torch.no_grad():
        return torch.stack([model.initial_state(x, N_PART, gen, h_hist=h) for x, h in zip(xh, hh)])


def det_state(model, xh, hh):
    """(M, 1, n_z): `dishctl.latent.pathloss.det_state` (q0's mean at the first frame, stepped through the
    history under the recorded commands plus the inference net's feed-forward controls), as one particle."""
    return pathloss.det_state(model, model.normalise(xh), hh).unsqueeze(1)


def rollout(model, z0, hs, p0):
    """Particle-mean planar positions (M, S, 2) after steps 1..S, differentiable in model.dyn:
    `dishctl.latent.pathloss.rollout_positions` of every particle, averaged."""
    M, n = z0.shape[:2]
    pos = pathloss.rollout_positions(model, z0.reshape(M * n, -1), hs.repeat_interleave(n, 0), p0.repeat_interleave(n, 0))
    return pos.view(M, n, -1, 2).mean(1)


def held_elbo(model, path, held):
    ws = read_windows(path, K=K)
    hw = ws.subset(np.flatnonzero(np.isin(ws.episode, held)))
    idx = np.arange(0, len(hw.x), max(1, len(hw.x) // 256))
    xn = model.normalise(torch.as_tensor(hw.x[idx], dtype=torch.float32))
    with torch.no_grad():
        res = model.elbo_normalised(xn, torch.as_tensor(hw.h[idx], dtype=torch.float32), torch.Generator().manual_seed(0))
    return float(res.elbo.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("artifact", help="a DISH fit-latent artifact id, e.g. reference/iter-1/fit-latent-dish")
    ap.add_argument("--steps", type=int, default=1000, help="Adam steps on the dynamics")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--train", choices=("dyn", "dyn+inf"), default="dyn",
                    help="dyn: the dynamics from the particle filter's states; dyn+inf: the inference net too, "
                         "from a differentiable inference")
    ap.add_argument("--elbo-weight", type=float, default=0.0,
                    help="with --train dyn+inf: add this times minus the ELBO of 64 training windows per step, "
                         "and train the decoder too")
    ap.add_argument("--save", default=None, help="write the probed model's state dict here")
    ap.add_argument("--artifacts", default="artifacts")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    st = ArtifactStore(args.artifacts)
    art = st.get(args.artifact)
    model = load_internal_model(art, art.manifest["variant"], "cpu")
    if model.kind != "dish" or model.meta.step_motion:
        raise SystemExit("the probe takes a DISH model on an instantaneous feature set (vel90)")
    roll = st.get(art.manifest["extra"]["rollouts"])
    path = roll.file("rollouts.h5")
    held = [int(e) for e in art.manifest["extra"]["held_out_episodes"]]
    train_ids = [e for e in range(int(read_attrs(path)["n_episodes"])) if e not in held]
    train, held_eps = read_episodes(path, train_ids), read_episodes(path, held)
    t0 = time.time()
    XH, HH, H, P, T = start_grid(train)
    Z = pf_states(model, XH, HH, torch.Generator().manual_seed(0))
    print(f"{art.id}: {len(Z)} training starts from {len(train)} episodes ({time.time() - t0:.0f} s); "
          f"{len(held_eps)} held-out episodes", flush=True)

    joint = args.train == "dyn+inf"
    if joint:
        XHh, HHh, Hh, Ph, Th = start_grid(held_eps)

    def start_state(b: torch.Tensor | slice) -> torch.Tensor:
        return det_state(model, XH[b], HH[b]) if joint else Z[b]

    def report(tag: str) -> None:
        r = open_loop_root_error(model, held_eps, K, n_particles=32, seed=0)
        with torch.no_grad():
            fit = float(((rollout(model, start_state(slice(0, 400)), H[:400], P[:400]) - T[:400, 1:]) ** 2)
                        .sum(-1).mean().sqrt())
            det = ""
            if joint:
                e = (rollout(model, det_state(model, XHh, HHh), Hh, Ph) - Th[:, 1:]).norm(dim=-1)  # (M, S)
                det = f"; det. inference, held out: 1 s {float(e[:, 9].mean()):.3f} m, 5 s {float(e[:, -1].mean()):.3f} m"
        print(f"{tag}: held-out open-loop error 1 s {r['root_err_1s']:.3f} m, 5 s {r['root_err_5s']:.3f} m "
              f"(floor {r['floor_root_err_5s']:.3f}); held-out ELBO {held_elbo(model, path, held):.1f}; "
              f"training starts' path RMS over 5 s {fit:.3f} m{det}", flush=True)

    report("before")
    if args.elbo_weight > 0 and not joint:
        raise SystemExit("--elbo-weight needs --train dyn+inf")
    params = list(model.dyn.parameters()) + (list(model.inf.parameters()) if joint else [])
    if args.elbo_weight > 0:
        params += list(model.gen.parameters())
        ws = read_windows(path, K=K)
        tw = ws.subset(np.flatnonzero(~np.isin(ws.episode, held)))
        TX = model.normalise(torch.as_tensor(tw.x, dtype=torch.float32))
        TH = torch.as_tensor(tw.h, dtype=torch.float32)
    opt = torch.optim.Adam(params, lr=args.lr)
    g = torch.Generator().manual_seed(1)
    t0 = time.time()
    for it in range(args.steps):
        b = torch.randint(0, len(Z), (BATCH,), generator=g)
        loss = ((rollout(model, start_state(b), H[b], P[b]) - T[b, 1:]) ** 2).sum(-1).mean()
        if args.elbo_weight > 0:
            wb = torch.randint(0, len(TX), (64,), generator=g)
            loss = loss - args.elbo_weight * model.elbo_normalised(TX[wb], TH[wb], g).elbo.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if it % 100 == 0 or it == args.steps - 1:
            print(f"  step {it}: minibatch loss {float(loss.detach()):.4f} ({time.time() - t0:.0f} s)", flush=True)
    report(f"after {args.steps} steps")
    if args.save:
        torch.save(model.state_dict(), args.save)


if __name__ == "__main__":
    main()
