"""The converted DeepMimic policy: layout of the tensors, forward pass, warm-start tensors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dishctl.errors import ConfigError
from dishctl.rl.deepmimic import (
    DeepMimicActor,
    checkpoint_prefix,
    load_actor,
    load_critic,
    load_tensors,
    policy_dir,
    warm_start_tensors,
)
from dishctl.rl.tfbundle import read_checkpoint

torch.set_num_threads(1)

# pybullet's port, pybullet_deep_mimic_env.build_action_offset / build_action_scale (spot checks)
PORT_OFFSET = {3: -0.2, 12: 1.57, 21: -1.57, 35: -1.57}
PORT_SCALE = {0: 0.20833333333333, 4: 0.25, 8: 0.12077294685990, 17: 0.079617834394}


def _numpy_actor(raw: dict[str, np.ndarray], s: np.ndarray) -> np.ndarray:
    """DeepMimic's actor computed straight from the TF variables (kernels are (in, out))."""
    p = "agent/main/actor"
    x = (s - raw["agent/resource/s_norm/mean"]) / raw["agent/resource/s_norm/std"]
    x = np.maximum(x @ raw[f"{p}/0/dense/kernel"] + raw[f"{p}/0/dense/bias"], 0)
    x = np.maximum(x @ raw[f"{p}/1/dense/kernel"] + raw[f"{p}/1/dense/bias"], 0)
    a_norm = x @ raw[f"{p}/dense/kernel"] + raw[f"{p}/dense/bias"]
    return a_norm * raw["agent/resource/a_norm/std"] + raw["agent/resource/a_norm/mean"]


def _states(n: int, seed: int) -> np.ndarray:
    raw = read_checkpoint(policy_dir() / "humanoid3d_walk.ckpt")
    mean, std = raw["agent/resource/s_norm/mean"], raw["agent/resource/s_norm/std"]
    rng = np.random.default_rng(seed)
    return (mean + std * rng.standard_normal((n, 197))).astype(np.float32)


def test_name_resolution():
    prefix = checkpoint_prefix("deepmimic:humanoid3d_walk")
    assert prefix == policy_dir() / "humanoid3d_walk.ckpt"
    assert checkpoint_prefix("humanoid3d_walk") == prefix
    assert checkpoint_prefix(str(prefix)) == prefix
    with pytest.raises(ConfigError, match="humanoid3d_walk"):  # the message lists what exists
        checkpoint_prefix("deepmimic:humanoid3d_moonwalk")


def test_action_normaliser_is_deepmimic_offset_and_scale():
    t = load_tensors("deepmimic:humanoid3d_walk")
    for i, off in PORT_OFFSET.items():  # a_mean = -offset
        assert t["a_mean"][i].item() == pytest.approx(-off, abs=1e-6)
    for i, sc in PORT_SCALE.items():  # a_std = 1 / scale
        assert t["a_std"][i].item() == pytest.approx(1.0 / sc, rel=1e-5)
    # the phase is not normalised by statistics: offset -0.5, scale 2
    assert t["s_mean"][0].item() == pytest.approx(0.5) and t["s_std"][0].item() == pytest.approx(0.5)
    assert t["val_mean"].item() == pytest.approx(10.0) and t["val_std"].item() == pytest.approx(10.0)


@pytest.mark.parametrize("name", ["humanoid3d_walk", "humanoid3d_backflip"])
def test_actor_matches_the_tf_graph_computed_in_numpy(name):
    raw = read_checkpoint(policy_dir() / f"{name}.ckpt")
    actor = load_actor(f"deepmimic:{name}")
    s = _states(16, seed=3)
    with torch.no_grad():
        a = actor(torch.from_numpy(s)).numpy()
    ref = _numpy_actor(raw, s.astype(np.float64))
    assert a.shape == (16, 36)
    np.testing.assert_allclose(a, ref, rtol=1e-4, atol=1e-4)
    # a different state gives a different action (the network is not constant)
    assert np.abs(a[0] - a[1]).max() > 1e-2
    np.testing.assert_allclose(actor.act(s[0]), a[0], rtol=1e-5, atol=1e-5)


def test_critic_value_in_deepmimic_range():
    critic = load_critic("deepmimic:humanoid3d_walk")
    with torch.no_grad():
        v = critic(torch.from_numpy(_states(32, seed=4)))
    assert v.shape == (32,)
    # values are discounted sums of rewards in [0, 1] with gamma 0.95: roughly within [0, 20]
    assert torch.all(v > -5) and torch.all(v < 25) and v.std() > 0


def test_warm_start_tensors_ignore_h_at_init():
    t = warm_start_tensors("deepmimic:humanoid3d_walk", n_h=1)
    assert t["actor.0.weight"].shape == (1024, 198) and t["critic.0.weight"].shape == (1024, 198)
    assert torch.all(t["actor.0.weight"][:, 197:] == 0)
    # an actor taking [s_norm, h] built from these tensors reproduces DeepMimic for any h
    s = torch.from_numpy(_states(8, seed=5))
    ref = load_actor()(s)
    s_norm = (s - t["s_mean"]) / t["s_std"]
    for h in (-1.0, 0.0, 1.0):
        x = torch.cat([s_norm, torch.full((8, 1), h)], dim=1)
        x = torch.relu(x @ t["actor.0.weight"].T + t["actor.0.bias"])
        x = torch.relu(x @ t["actor.1.weight"].T + t["actor.1.bias"])
        a = (x @ t["actor.2.weight"].T + t["actor.2.bias"]) * t["a_std"] + t["a_mean"]
        torch.testing.assert_close(a, ref, rtol=1e-5, atol=1e-5)


def test_actor_state_dict_roundtrip(tmp_path):
    actor = load_actor()
    torch.save(actor.state_dict(), tmp_path / "a.pt")
    other = DeepMimicActor()
    other.load_state_dict(torch.load(tmp_path / "a.pt", weights_only=True))
    s = torch.from_numpy(_states(4, seed=6))
    torch.testing.assert_close(other(s), actor(s))
