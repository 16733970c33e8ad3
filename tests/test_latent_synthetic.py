"""Correctness on a system with known ground truth (`dishctl.latent.synthetic`): a commanded limit
cycle (phase speed and yaw-rate drift set by h, which shifts the mean of the input noise as in
DISH's prior) seen through a fixed random nonlinear map of 12 features with observation noise
(noise floor 0.2 of the feature std).

Default suite (short fits, learning rate 1e-2 so that they converge in seconds):
  * the APIAE ELBO on held-out windows improves steadily;
  * held-out reconstruction RMS < 0.35 of the data std (the mean predictor scores 1.0);
  * open-loop predictions under held-out (sinusoidal) command sequences beat the mean predictor at
    each of the K steps and start at the noise floor;
  * the path-integral adaptation tightens the bound: ELBO with R = 4 > R = 1 on held-out windows;
  * the three baselines, fitted on the same windows, side by side.
`-m slow`: longer fits with tighter bounds, and an R = 4-trained vs R = 1-trained comparison.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dishctl.latent.batch import WindowTensors
from dishctl.latent.config import APIAEConfig, FitLatentConfig
from dishctl.latent.metrics import evaluate
from dishctl.latent.synthetic import SyntheticSystem, make_windowsets, open_loop_errors
from dishctl.latent.train import fit

torch.set_num_threads(1)
SYSTEM = SyntheticSystem(n_x=12, seed=0)


@pytest.fixture(scope="module")
def data():
    return make_windowsets(SYSTEM, n_seq=64, T=40, K=10, hop=3, seed=0)


def _cfg(model: str, steps: int, n_train: int, batch: int = 16, L: int = 16, R: int = 4, evals: int = 6, **kw):
    epochs = max(1, steps * batch // n_train)
    return FitLatentConfig(model=model, apiae=APIAEConfig(L=L, R=R), epochs=epochs, batch_size=batch,
                           eval_every=max(1, epochs // evals), lr=1e-2, num_threads=1, seed=0, **kw)


@pytest.fixture(scope="module")
def dish(data):
    train, held = data
    return fit(train, held, _cfg("dish", 600, len(train)))


def test_elbo_improves_steadily(dish):
    held_elbo = [r["held_elbo"] for r in dish.curve if "held_elbo" in r]
    assert len(held_elbo) >= 5
    assert held_elbo[-1] - held_elbo[0] > 100.0  # nats per window
    assert all(b > a - 5.0 for a, b in zip(held_elbo, held_elbo[1:]))  # no collapse along the way
    train_elbo = [r["train_elbo"] for r in dish.curve]
    assert np.mean(train_elbo[-3:]) > np.mean(train_elbo[:3]) + 80.0


def test_reconstruction_rms_below_a_third_of_the_data_std(dish):
    assert dish.metrics["held_recon_rms"] < 0.35
    assert dish.metrics["held_recon_rms_raw"] < 0.35 * float(np.sqrt(np.mean(dish.train.x_std ** 2)))


def test_open_loop_predictions_track_the_truth_for_K_steps(dish, data):
    train, _ = data
    e = open_loop_errors(dish.model, SYSTEM, train.x_mean, train.x_std, K=10)
    print("\nopen-loop RMS per step (fraction of std):", e["model"].round(2), "mean predictor:", e["mean"].round(2))
    assert e["model"][0] < 2.0 * e["noise"][0]  # starts at the noise floor: the state is inferred
    assert (e["model"] < 0.95 * e["mean"]).all()  # better than knowing nothing, at every one of the K steps
    assert e["model"][:5].mean() < 0.7 * e["mean"][:5].mean()


def test_path_integral_adaptation_tightens_the_bound(dish, data):
    """The paper's reason for APIAE: adapting q0 and u with the particle weights (R = 4) gives a
    better ELBO on held-out data than the amortised guess alone (R = 1)."""
    _, held = data
    model = dish.model
    ho = WindowTensors(held, model)
    rows = {}
    for R in (1, 2, 4):
        model.cfg.R = R
        rows[R] = evaluate(model, ho, seed=7)["elbo"]
    model.cfg.R = 4
    print("\nheld-out ELBO [nats/window] by R:", {r: round(v, 2) for r, v in rows.items()})
    assert rows[4] > rows[1] + 0.5
    assert rows[2] > rows[1]


def test_baselines_side_by_side_on_the_same_windows(data, dish):
    train, held = data
    table = {"dish": (dish.metrics["held_recon_rms"],
                      open_loop_errors(dish.model, SYSTEM, train.x_mean, train.x_std)["model"])}
    for kind in ("sas", "shs", "zaz"):
        res = fit(train, held, _cfg(kind, 300, len(train)))
        curve = [r["held_recon_rms"] for r in res.curve if "held_recon_rms" in r]
        assert curve[-1] < 0.6 * curve[0], kind  # each baseline learns from the same windows
        table[kind] = (res.metrics["held_recon_rms"],
                       open_loop_errors(res.model, SYSTEM, train.x_mean, train.x_std)["model"])
    print("\nmodel  held-out recon RMS   open-loop RMS at steps 1, 5, 10 (fraction of std)")
    for k, (rec, ol) in table.items():
        print(f"{k:5s}  {rec:18.3f}   {ol[0]:.2f} {ol[4]:.2f} {ol[9]:.2f}")
    # shs' is driven by h like DISH; its K-step rollout is trained directly and must beat the mean
    assert (table["shs"][1] < 0.9).all()


@pytest.mark.slow
def test_longer_fits_tighter_bounds_and_R4_vs_R1_training(data):
    train, held = data
    res4 = fit(train, held, _cfg("dish", 2500, len(train), batch=16, L=32, R=4, evals=10))
    res1 = fit(train, held, _cfg("dish", 2500, len(train), batch=16, L=32, R=1, evals=10))
    e4 = open_loop_errors(res4.model, SYSTEM, train.x_mean, train.x_std)
    e1 = open_loop_errors(res1.model, SYSTEM, train.x_mean, train.x_std)
    ho = WindowTensors(held, res4.model)
    table = {}
    for name, res in (("trained R=4", res4), ("trained R=1", res1)):
        m = res.model
        for R in (1, 4):
            m.cfg.R = R
            table[(name, R)] = evaluate(m, ho, seed=7)["elbo"]
    print("\nheld-out ELBO [nats/window]   eval R=1   eval R=4")
    for name in ("trained R=4", "trained R=1"):
        print(f"{name:28s} {table[(name, 1)]:9.2f} {table[(name, 4)]:9.2f}")
    print("open-loop RMS R=4-trained:", e4["model"].round(2), " R=1-trained:", e1["model"].round(2))
    assert res4.metrics["held_recon_rms"] < 0.3
    assert (e4["model"] < 0.7 * e4["mean"]).all() and e4["model"].mean() < 0.45 * e4["mean"].mean()
    assert table[("trained R=4", 4)] > table[("trained R=1", 1)]


def test_planner_style_root_path_predictions_and_latent_structure(dish, tmp_path):
    """On whole held-out episodes: the open-loop root path 1 s ahead is far better than 'standing
    still' (the character walks ~1 m/s), and the latent trajectory is a gait limit cycle: most of
    its variance sits at the system's 1 Hz gait frequency, in every command bin."""
    from dishctl.latent.quality import quality_report
    from dishctl.latent.synthetic import episode_sequences

    eps = episode_sequences(SYSTEM, n=4, T=80)
    q = quality_report(dish.model, eps, K=10, gait_hz=SYSTEM.f0, figure=tmp_path / "latent.png", n_particles=16)
    moved_1s = np.mean([np.linalg.norm(e.pose[t + 10, :2] - e.pose[t, :2]) for e in eps for t in range(9, 69, 10)])
    print("\nquality:", {k: round(v, 3) for k, v in q.items()}, "distance walked in 1 s:", round(moved_1s, 2))
    assert q["root_err_1s"] < 0.3 * moved_1s
    assert q["floor_root_err_1s"] < q["root_err_1s"]  # integrating the true features is the floor
    assert q["root_err_5s_n"] > 0 and q["root_err_5s"] > q["root_err_1s"]
    shares = [v for k, v in q.items() if k.startswith("gait_share@")]
    assert len(shares) >= 2 and min(shares) > 0.5
    assert all(abs(v - SYSTEM.f0) < 0.25 for k, v in q.items() if k.startswith("peak_hz@"))
    assert (tmp_path / "latent.png").stat().st_size > 10_000
