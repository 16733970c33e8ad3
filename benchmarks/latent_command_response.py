"""Does the internal model steer? Open-loop yaw rate by command of a DISH model.

    PYTHONPATH=. .venv/bin/python benchmarks/latent_command_response.py reference/iter-1/fit-latent-dish \
        [<train_state.pt of a running fit> [<noise_dt of that fit>]]

From 18 held-out starts (6 held-out episodes of reference/iter-1/collect-rollouts x 3 times), the
model's state is inferred from the last 10 frames, then rolled open loop for 5 s under a constant h
(32 particles, model noise on); the decoded yaw rate is averaged. A model that steers gives yaw
ordered by h like the data (about +35 / +5 / -25 deg/s at h < -0.5 / |h| < 0.5 / h > 0.5). Also
prints the open-loop root error of dishctl.latent.quality. The held-out episode list is the fit's
(manifest extra.held_out_episodes of the reference DISH fit).
"""
import sys, json, numpy as np, torch
from dishctl.store import ArtifactStore
from stages.evaluate import load_internal_model
from dishctl.latent.rollouts import read_episodes
from dishctl.latent.quality import open_loop_root_error
st = ArtifactStore('artifacts')
m = load_internal_model(st.get(sys.argv[1]), 'dish', 'cpu')
if len(sys.argv) > 2:
    d = torch.load(sys.argv[2], weights_only=False)
    m.load_state_dict(d['model']); m.noise_dt = float(sys.argv[3]) if len(sys.argv) > 3 else m.noise_dt
    print('checkpoint epoch', d['epoch'], json.loads(d['progress']) if isinstance(d['progress'], str) else d['progress'])
roll = st.get('reference/iter-1/collect-rollouts')
held = [0, 2, 31, 32, 42, 62]
eps = read_episodes(roll.file('rollouts.h5'), held)
gen = torch.Generator().manual_seed(0)
for hc in [-1.5, -1.0, 0.0, 1.0, 1.5]:
    ys = []
    for ep in eps:
        for t0 in (9, 60, 120):
            x_hist = torch.as_tensor(ep.x[t0-9:t0+1]); h_hist = torch.as_tensor(ep.h[t0-9:t0+1], dtype=torch.float32)
            with torch.no_grad():
                s = m.initial_state(x_hist, 32, gen, h_hist=h_hist)
                for k in range(50):
                    ys.append(m.root_motion(s)[:, 2].mean().item())
                    s = m.step(s, torch.full((32, 1), hc), torch.randn(32, m.n_noise, generator=gen))
    print(f'h={hc:+.1f}: open-loop yaw {np.degrees(np.mean(ys)):+.1f} deg/s')
print({k: round(v, 3) for k, v in open_loop_root_error(m, eps, 10).items()})
