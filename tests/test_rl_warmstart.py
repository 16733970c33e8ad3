"""Warm start from DeepMimic's walk policy: the extended actor is the original one and ignores h."""

import numpy as np
import pytest
import torch

from dishctl.rl.config import ImitateConfig
from dishctl.rl.envs import EnvFacts
from dishctl.rl.ppo import PPOLearner
from dishctl.rl.sampler import numpy_mlp_forward
from dishctl.rl.train import apply_init

torch.set_num_threads(1)


def _humanoid_facts():
    layout = pytest.importorskip("dishctl.sim.layout")
    off, sc = np.asarray(layout.ACTION_OFFSET), np.asarray(layout.ACTION_SCALE)
    return EnvFacts(n_s=197, n_a=36, a_mean=-off, a_std=1 / sc, a_min=np.asarray(layout.ACTION_LOW),
                    a_max=np.asarray(layout.ACTION_HIGH), dt=1 / 30)


def test_deepmimic_init_reproduces_walk_policy_and_h_starts_without_effect():
    deepmimic = pytest.importorskip("dishctl.rl.deepmimic")
    cfg = ImitateConfig()
    learner = PPOLearner(_humanoid_facts(), 1, 3, cfg.network, cfg.ppo, seed=0)
    info = apply_init(learner, "deepmimic:humanoid3d_walk", n_h=1)
    assert info["a_norm_max_diff_vs_env"] < 1e-5  # the converter's action normaliser = dishctl.sim.layout's
    ref = deepmimic.load_actor()
    s = ref.s_mean + ref.s_std * torch.randn(16, 197, generator=torch.Generator().manual_seed(0))
    p = learner.policy_params(noise=0.02, rate=1.0)
    outs = []
    for h in (-1.0, 0.0, 1.0):
        x = (s.numpy() - p["s_mean"]) / p["s_std"]
        mu = numpy_mlp_forward(p["layers"], np.concatenate([x, np.full((16, 1), h)], 1).astype(np.float32))
        outs.append(mu * p["a_std"] + p["a_mean"])
    with torch.no_grad():
        a_ref = ref(s).numpy()
    for a in outs:
        np.testing.assert_allclose(a, a_ref, atol=2e-5)
    assert torch.count_nonzero(learner.actor.w_h) == 0
    # the normaliser is carried over and frozen (full), the critic copied to every task
    assert float(learner.s_norm.count) >= cfg.ppo.normalizer_samples
    c0 = [m.weight for m in learner.critics.nets[0] if isinstance(m, torch.nn.Linear)][0]
    c2 = [m.weight for m in learner.critics.nets[2] if isinstance(m, torch.nn.Linear)][0]
    assert torch.equal(c0, c2)
