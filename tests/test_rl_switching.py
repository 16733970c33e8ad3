"""Commands that change inside training episodes, and the KL-adaptive actor step."""

import numpy as np
import pytest
import torch

from dishctl.rl.config import CommandScheduleConfig, ToyEnvConfig
from dishctl.rl.envs import EnvSpec
from dishctl.rl.networks import Actor
from dishctl.rl.ppo import PPOLearner, build_batch
from dishctl.rl.sampler import InlineSampler, RolloutWorker, WorkerArgs
from tests._rl_helpers import toy_config

torch.set_num_threads(1)
W = [-1.0, 0.0, 1.0]


def _params(n_s=8, n_a=4):
    torch.manual_seed(0)
    actor = Actor(n_s, 1, n_a, [32, 32], 0.5)
    return {"layers": actor.numpy_layers(), "s_mean": np.zeros(n_s, np.float32), "s_std": np.ones(n_s, np.float32),
            "a_mean": np.zeros(n_a), "a_std": np.ones(n_a), "noise": 0.1, "rate": 1.0}


def _task_runs(task_row: np.ndarray, ends: np.ndarray) -> list[int]:
    """Lengths of constant-task runs inside episodes along one env's row."""
    runs, n = [], 1
    for k in range(1, len(task_row)):
        if ends[k - 1] or task_row[k] != task_row[k - 1]:
            if not ends[k - 1]:
                runs.append(n)
            n = 1
        else:
            n += 1
    return runs


def test_tasks_switch_inside_episodes_at_the_scheduled_intervals():
    spec = EnvSpec("toy", ToyEnvConfig(episode_steps=400, fall_bound=1e9).model_dump())
    dt = ToyEnvConfig().dt
    w = RolloutWorker(spec, 2, 0, 1, W, [0, 1, 2], switch_every_s=(0.5, 1.0))
    w.reseed(0)
    seg = w.sample(_params(), 300)
    np.testing.assert_array_equal(seg.h[..., 0], np.asarray(W)[seg.task])  # h follows the task
    ends = seg.terminated | seg.truncated
    for e in range(2):
        runs = _task_runs(seg.task[e], ends[e])
        assert len(runs) >= 8
        assert all(round(0.5 / dt) <= n <= round(1.0 / dt) for n in runs), runs
    # a switch always goes to another task
    changes = (seg.task[:, 1:] != seg.task[:, :-1]) & ~ends[:, :-1]
    assert changes.sum() == w.switches > 0


def test_no_schedule_means_one_task_per_episode_and_schedules_are_reproducible():
    spec = EnvSpec("toy", ToyEnvConfig(episode_steps=50).model_dump())
    fixed = RolloutWorker(spec, 2, 0, 1, W, [0, 1, 2])
    fixed.reseed(0)
    seg = fixed.sample(_params(), 200)
    ends = seg.terminated | seg.truncated
    assert not ((seg.task[:, 1:] != seg.task[:, :-1]) & ~ends[:, :-1]).any()
    a, b = (InlineSampler([WorkerArgs(spec, 2, 0, 5, W, [0, 1, 2], switch_every_s=(0.2, 0.6))]) for _ in range(2))
    a.reseed(1)
    b.reseed(1)
    sa, sb = a.sample(_params(), 120)[0], b.sample(_params(), 120)[0]
    np.testing.assert_array_equal(sa.task, sb.task)
    np.testing.assert_array_equal(sa.s, sb.s)


@pytest.mark.parametrize("bad", [[1.0], [2.0, 1.0], [0.0, 1.0], [1.0, float("inf")]])
def test_schedule_validation(bad):
    with pytest.raises(ValueError, match="switch_every_s"):
        CommandScheduleConfig(switch_every_s=bad)


def _learner_and_batch(desired_kl: float, lr: float = 1e-3):
    cfg = toy_config(ppo={"desired_kl": desired_kl, "actor_opt": {"kind": "adam", "lr": lr, "weight_decay": 0.0},
                          "h_lr_scale": 10.0})
    spec = EnvSpec("toy", cfg.toy.model_dump())
    from dishctl.rl.envs import env_facts

    learner = PPOLearner(env_facts(spec), 1, 3, cfg.network, cfg.ppo, seed=0)
    w = RolloutWorker(spec, 4, 0, 1, W, [0, 1, 2])
    w.reseed(0)
    seg = w.sample(learner.policy_params(0.2, 1.0), 256)
    return learner, build_batch([seg])


def test_kl_adaptive_step_shrinks_when_steps_are_too_large_and_grows_when_too_small():
    big, batch = _learner_and_batch(desired_kl=1e-9, lr=1e-3)
    big.update(batch, noise=0.2)
    assert big.actor_lr < 1e-3 / 1.5**3
    assert big.actor_opt.param_groups[1]["lr"] == pytest.approx(10.0 * big.actor_lr)  # h weights keep their ratio
    small, batch = _learner_and_batch(desired_kl=1e3, lr=1e-6)
    stats = small.update(batch, noise=0.2)
    assert small.actor_lr > 1e-6 * 1.5**3 and stats["actor_lr"] == small.actor_lr
    assert small.actor_lr <= small.cfg.actor_lr_bounds[1]
    fixed, batch = _learner_and_batch(desired_kl=1.0, lr=1e-4)
    fixed.cfg = fixed.cfg.model_copy(update={"desired_kl": None})
    fixed.update(batch, noise=0.2)
    assert fixed.actor_lr == 1e-4


def _episode_tasks(seg) -> list[int]:
    """The task of each episode start (step 0 and every step after an end) over all envs."""
    ends = seg.terminated | seg.truncated
    out = []
    for e in range(seg.task.shape[0]):
        out.append(int(seg.task[e, 0]))
        out += [int(seg.task[e, k + 1]) for k in np.flatnonzero(ends[e, :-1])]
    return out


def test_task_weights_set_how_often_each_task_starts_an_episode():
    spec = EnvSpec("toy", ToyEnvConfig(episode_steps=5).model_dump())
    only_right = RolloutWorker(spec, 2, 0, 1, W, [0, 1, 2], task_weights=[0.0, 0.0, 1.0])
    only_right.reseed(0)
    assert set(_episode_tasks(only_right.sample(_params(), 100))) == {2}
    weighted = RolloutWorker(spec, 4, 0, 1, W, [0, 1, 2], task_weights=[1.0, 1.0, 2.0])
    weighted.reseed(0)
    starts = np.asarray(_episode_tasks(weighted.sample(_params(), 500)))
    assert len(starts) >= 300
    share = np.bincount(starts, minlength=3) / len(starts)
    np.testing.assert_allclose(share, [0.25, 0.25, 0.5], atol=0.07)
    # a switch draws among the other tasks by their weights: from task 2, never back to it, 0 and 1 alike
    sw = RolloutWorker(spec, 2, 0, 1, W, [0, 1, 2], switch_every_s=(0.1, 0.1), task_weights=[0.0, 1.0, 3.0])
    sw.reseed(0)
    seg = sw.sample(_params(), 100)
    assert set(np.unique(seg.task)) <= {1, 2} and sw.switches > 0


def test_task_weights_are_checked_against_the_trained_tasks():
    from dishctl.rl.config import ImitateConfig

    assert ImitateConfig(task_weights=[1, 1, 2]).task_weights == [1, 1, 2]
    for bad in ([1, 1], [0, 0, 0], [1, -1, 1], [1, float("nan"), 1]):
        with pytest.raises(ValueError, match="task_weights"):
            ImitateConfig(task_weights=bad)
    with pytest.raises(ValueError, match="task_weights"):
        ImitateConfig(tasks=[0, 2], task_weights=[1, 1, 1])
