"""The converted walk policy walks in pybullet's own DeepMimic port (proves the conversion)."""

from __future__ import annotations

import pytest
import torch

from dishctl.rl.deepmimic import load_actor
from tests._port_runner import PortRunner

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def port():
    return PortRunner("humanoid3d_walk")


def test_converted_walk_policy_walks_in_the_port(port):
    actor = load_actor("deepmimic:humanoid3d_walk")
    r = port.episode(actor.act, phase=0.1, seconds=3.0)
    assert not r["fell"] and r["seconds"] == pytest.approx(3.0)
    assert r["mean_reward"] > 0.75  # imitation reward of the port, in [0, 1]
    assert r["distance"] > 2.0  # DeepMimic's walk: ~0.88 m/s


def test_neutral_action_falls_in_the_port(port):
    """The same episode with the policy replaced by its action offset (zero normalised action)
    falls at once: walking above is the network's doing."""
    a_mean = load_actor().a_mean.double().numpy()
    r = port.episode(lambda s: a_mean, phase=0.1, seconds=3.0)
    assert r["fell"] and r["seconds"] < 1.0
