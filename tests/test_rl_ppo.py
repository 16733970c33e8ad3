"""PPO maths and the smoke-profile learning test."""

import math

import numpy as np
import pytest
import torch

from dishctl.errors import ConfigError
from dishctl.rl.ppo import td_lambda_returns
from dishctl.rl.train import read_log, train
from tests._rl_helpers import toy_config

torch.set_num_threads(1)


def _deepmimic_return(r, gamma, lam, v):
    """DeepMimic rl_util.compute_return for one path: v has len(r) + 1 entries."""
    ret = np.zeros(len(r))
    ret[-1] = r[-1] + gamma * v[-1]
    for i in reversed(range(len(r) - 1)):
        ret[i] = r[i] + gamma * ((1 - lam) * v[i + 1] + lam * ret[i + 1])
    return ret


def test_td_lambda_matches_deepmimic_per_path():
    g = np.random.default_rng(0)
    T = 12
    r = g.uniform(size=(1, T))
    v = g.uniform(0, 20, size=(1, T))
    # an episode ends (fell) after step 4: value after it is the fail value 0; a new one starts at 5
    end = np.zeros((1, T), bool)
    end[0, 4] = True
    end[0, -1] = True
    v_last = 7.0
    v_next = np.concatenate([v[:, 1:], [[v_last]]], axis=1)
    v_next[0, 4] = 0.0
    G = td_lambda_returns(r, v, v_next, end, 0.95, 0.9)
    ref1 = _deepmimic_return(r[0, :5], 0.95, 0.9, np.concatenate([v[0, :5], [0.0]]))
    ref2 = _deepmimic_return(r[0, 5:], 0.95, 0.9, np.concatenate([v[0, 5:], [v_last]]))
    np.testing.assert_allclose(G[0], np.concatenate([ref1, ref2]), rtol=1e-12)
    # lambda = 0 is the one-step TD target
    G0 = td_lambda_returns(r, v, v_next, end, 0.95, 0.0)
    np.testing.assert_allclose(G0, r + 0.95 * v_next)


def _mean(rows, key, sl):
    vals = [r[key] for r in rows[sl] if not math.isnan(r[key])]
    return float(np.mean(vals))


def _balanced(rows, sl):
    """Per-step reward averaged over the three tasks (the task mix of a batch varies)."""
    return float(np.mean([_mean(rows, f"reward_per_step_t{t}", sl) for t in range(3)]))


def test_ppo_learns_toy_task_and_frozen_actor_does_not(tmp_path):
    """Smoke profile: in 30k samples the per-step reward must rise by > 0.08 (0.5 -> ~0.7);
    the same run with the actor never updated (a broken gradient) stays within noise."""
    rows = read_log(train(toy_config(), tmp_path / "learn").log)
    gain = _balanced(rows, slice(-4, None)) - _balanced(rows, slice(0, 4))
    frozen = toy_config(ppo={"critic_warmup_iters": 10_000})
    rows_f = read_log(train(frozen, tmp_path / "frozen").log)
    gain_f = _balanced(rows_f, slice(-4, None)) - _balanced(rows_f, slice(0, 4))
    assert gain > 0.08, f"PPO did not learn: reward/step gain {gain:.3f}"
    assert gain_f < 0.03, f"frozen actor 'learned': reward/step gain {gain_f:.3f}"
    # the tasks that need h (left / right: opposite references) both improved
    for t in (0, 2):
        assert _mean(rows, f"reward_per_step_t{t}", slice(-4, None)) > _mean(rows, f"reward_per_step_t{t}", slice(0, 4)) + 0.05
    assert all(r["actor_trained"] == 1.0 for r in rows) and all(r["actor_trained"] == 0.0 for r in rows_f)


def test_iteration_two_needs_planner(tmp_path):
    with pytest.raises(ConfigError, match="planner"):
        train(toy_config(iteration=2), tmp_path)


def test_critic_warmup_leaves_actor_untouched(tmp_path):
    from dishctl.rl.checkpoint import load_checkpoint

    cfg = toy_config(total_samples=3 * 1024, ppo={"critic_warmup_iters": 3})
    res = train(cfg, tmp_path / "a")
    from dishctl.rl.envs import env_facts
    from dishctl.rl.ppo import PPOLearner
    from dishctl.rl.train import env_spec_of

    fresh = PPOLearner(env_facts(env_spec_of(cfg)), 1, 3, cfg.network, cfg.ppo, cfg.seed)
    d = load_checkpoint(res.checkpoint)
    for k, v in fresh.actor.state_dict().items():
        assert torch.equal(v, d["learner"]["actor"][k]), k
    assert any(not torch.equal(v, d["learner"]["critics"][k]) for k, v in fresh.critics.state_dict().items())


def test_concurrent_actor_and_critic_steps_equal_the_sequential_update():
    # the actor's and the critics' steps run in two threads: the result must be the interleaved loop's, bit for bit
    from dishctl.rl.envs import env_facts
    from dishctl.rl.ppo import PPOLearner, build_batch
    from dishctl.rl.sampler import InlineSampler, WorkerArgs
    from dishctl.rl.train import env_spec_of

    cfg = toy_config(ppo={"epochs": 2, "desired_kl": 0.01, "batch_size": 512, "minibatch_size": 96})
    spec = env_spec_of(cfg)
    facts = env_facts(spec)
    learners = [PPOLearner(facts, 1, 3, cfg.network, cfg.ppo, 5) for _ in range(2)]
    learners[0].concurrent_update, learners[1].concurrent_update = True, False
    sampler = InlineSampler([WorkerArgs(spec, 4, i, 5, cfg.command_weights, cfg.task_ids()) for i in range(2)])
    sampler.reseed(0)
    stats = [[], []]
    for it in range(3):
        batch = build_batch(sampler.sample(learners[0].policy_params(0.2, 0.6), 64))
        for learner, st in zip(learners, stats):
            st.append(learner.update(batch, noise=0.2, train_actor=it > 0))
    for a, b in zip(*stats):
        assert all(a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])) for k in a), (a, b)
    for part in ("actor", "critics"):
        sa, sb = learners[0].state_dict()[part], learners[1].state_dict()[part]
        for k in sa:
            assert torch.equal(sa[k], sb[k]), (part, k)
    assert learners[0].actor_lr == learners[1].actor_lr
