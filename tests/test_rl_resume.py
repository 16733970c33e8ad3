"""Checkpoints: an interrupted and resumed run gives exactly the uninterrupted curve."""

import math

import numpy as np
import pytest
import torch

from dishctl.errors import ConfigError
from dishctl.rl.checkpoint import load_checkpoint, load_policy
from dishctl.rl.train import TIMING_COLUMNS, read_log, train
from tests._rl_helpers import toy_config

torch.set_num_threads(1)


def _curve(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def _same(a, b):
    return len(a) == len(b) and all(
        set(x) == set(y) and all((math.isnan(x[k]) and math.isnan(y[k])) or x[k] == y[k] for k in x)
        for x, y in zip(a, b))


def test_resume_reproduces_curve_exactly(tmp_path):
    cfg = toy_config(total_samples=8 * 1024, checkpoint_every=2)
    full = train(cfg, tmp_path / "full")
    part = train(cfg, tmp_path / "part", stop_after_iterations=4)  # as if killed after the 4th
    assert part.iteration == 4
    resumed = train(cfg, tmp_path / "part", resume=True)
    a, b = _curve(read_log(full.log)), _curve(read_log(resumed.log))
    assert len(a) == 8 and _same(a, b)
    da, db = load_checkpoint(full.checkpoint), load_checkpoint(resumed.checkpoint)
    for k in da["learner"]["actor"]:
        assert torch.equal(da["learner"]["actor"][k], db["learner"]["actor"][k])
    # a different seed gives a different curve (so the equality above is not vacuous)
    other = train(toy_config(total_samples=4 * 1024, checkpoint_every=2, seed=4), tmp_path / "other")
    assert not _same(a[:4], _curve(read_log(other.log)))


def test_resume_after_kill_mid_interval_loses_at_most_one_interval(tmp_path):
    cfg = toy_config(total_samples=6 * 1024, checkpoint_every=2)
    train(cfg, tmp_path / "r", stop_after_iterations=2)
    # simulate a kill after iteration 3: the log has a row past the checkpoint, latest.pt is at 2
    log = (tmp_path / "r" / "train_log.csv")
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines + [lines[-1].replace("2,", "3,", 1)]) + "\n")
    res = train(cfg, tmp_path / "r", resume=True)
    rows = read_log(res.log)
    assert [int(r["iteration"]) for r in rows] == list(range(1, 7))


def test_resume_refuses_changed_config(tmp_path):
    train(toy_config(total_samples=1024), tmp_path / "c")
    with pytest.raises(ConfigError, match="ppo"):
        train(toy_config(total_samples=2048, ppo={"ratio_clip": 0.3}), tmp_path / "c", resume=True)
    # only total_samples may grow
    res = train(toy_config(total_samples=2048), tmp_path / "c", resume=True)
    assert res.iteration == 2


def test_checkpoint_loads_weights_only_and_policy_acts(tmp_path):
    res = train(toy_config(total_samples=1024), tmp_path / "p")
    d = torch.load(res.checkpoint, weights_only=True)
    assert d["samples"] == 1024 and "actor_opt" in d["learner"] and "gen" in d["learner"]
    pol = load_policy(tmp_path / "p")
    s = np.zeros(8)
    a_left, a_right = pol.act(s, np.array([-1.0])), pol.act(s, np.array([1.0]))
    assert a_left.shape == (4,) and not np.allclose(a_left, a_right)


@pytest.mark.slow
def test_resume_is_exact_on_the_humanoid(tmp_path):
    """The same check on the physics humanoid, warm-started from DeepMimic's walk (about a minute)."""
    pytest.importorskip("dishctl.sim.env")
    cfg = toy_config(env_kind="humanoid", total_samples=4 * 512, checkpoint_every=2,
                     network={"actor_hidden": [1024, 512], "critic_hidden": [1024, 512]},
                     ppo={"batch_size": 512, "minibatch_size": 256, "critic_warmup_iters": 1,
                          "actor_opt": {"kind": "adam", "lr": 5e-6, "weight_decay": 5e-4},
                          "critic_opt": {"kind": "sgd", "lr": 0.01, "momentum": 0.9, "weight_decay": 0.0},
                          "exploration": {"noise_beg": 0.02, "noise_end": 0.02}},
                     sampler={"backend": "inline", "n_workers": 1, "envs_per_worker": 2})
    init = "deepmimic:humanoid3d_walk"
    full = train(cfg, tmp_path / "full", init=init)
    train(cfg, tmp_path / "part", init=init, stop_after_iterations=2)
    resumed = train(cfg, tmp_path / "part", init=init, resume=True)
    assert _same(_curve(read_log(full.log)), _curve(read_log(resumed.log)))


def test_resume_accepts_checkpoint_from_before_a_config_field_was_added(tmp_path):
    import json

    res = train(toy_config(total_samples=1024), tmp_path / "old")
    d = torch.load(res.checkpoint, weights_only=True)
    cfg = json.loads(d["config"])
    del cfg["init"]  # as written by a version without ImitateConfig.init
    d["config"] = json.dumps(cfg)
    torch.save(d, res.checkpoint)
    assert train(toy_config(total_samples=2048), tmp_path / "old", resume=True).iteration == 2
