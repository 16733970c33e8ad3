"""The registered gymnasium envs as gymnasium users meet them: quiet, and passing `check_env`."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker

import dishctl.sim
from dishctl.errors import ConfigError
from dishctl.rl.envs import EnvSpec, env_facts, facts_of
from dishctl.sim import layout
from dishctl.sim.env import HumanoidImitationEnv, HumanoidImitationNormalizedEnv

REPO = Path(__file__).resolve().parent.parent

# The raw env's actions are DeepMimic's PD targets (angles up to 12.56 rad) and its state has no
# physical bound on speeds: these three recommendations are what it is, and nothing else may appear.
RAW_ENV_WARNINGS = (
    "we recommend using a symmetric and normalized space",
    "observation space minimum value is -infinity",
    "observation space maximum value is infinity",
)


def _check_env_warnings(env_id: str) -> list[str]:
    """Every warning check_env (and the rgb_array render check) gives on `env_id`."""
    env = gym.make(env_id)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            # the declared 'human' mode opens pybullet's GUI, which needs a display: checked alone below
            check_env(env.unwrapped, skip_render_check=True)
            r = gym.make(env_id, render_mode="rgb_array")
            try:
                r.reset(seed=0)
                env_render_passive_checker(r.unwrapped)
            finally:
                r.close()
    finally:
        env.close()
    return [str(w.message) for w in caught]


def test_check_env_normalized_variant_gives_no_warning():
    assert _check_env_warnings(dishctl.sim.ENV_ID_NORMALIZED) == []


def test_check_env_raw_variant_gives_only_its_inherent_warnings():
    got = _check_env_warnings(dishctl.sim.ENV_ID)
    unexpected = [w for w in got if not any(k in w for k in RAW_ENV_WARNINGS)]
    assert unexpected == [] and len(got) == len(RAW_ENV_WARNINGS), got


@pytest.mark.parametrize("env_id", [dishctl.sim.ENV_ID, dishctl.sim.ENV_ID_NORMALIZED])
def test_gym_make_prints_nothing_unless_asked(env_id):
    code = f"import gymnasium as gym, dishctl.sim; e = gym.make({env_id!r}); e.reset(seed=0); e.step(e.action_space.sample()); e.close()"
    env = {k: v for k, v in __import__("os").environ.items() if k != "DISHCTL_VERBOSE"}
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=env, timeout=120)
    assert quiet.returncode == 0 and quiet.stdout == "" and quiet.stderr == "", quiet.stdout + quiet.stderr
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120,
                          env={**env, "DISHCTL_VERBOSE": "1"})
    assert loud.returncode == 0 and "pybullet build time" in loud.stdout + loud.stderr
    assert "urdfdom" in loud.stdout + loud.stderr


def test_normalized_actions_are_deepmimic_normalised_units():
    """a_norm on the normalised env drives the same physics as a_norm / scale - offset on the raw one."""
    raw, norm = HumanoidImitationEnv(), HumanoidImitationNormalizedEnv()
    try:
        a_norm = np.random.default_rng(0).uniform(-1, 1, layout.ACTION_SIZE).astype(np.float32)
        opts = {"task": 0, "phase": 0.25}
        s_raw, _ = raw.reset(seed=0, options=opts)
        s_norm, _ = norm.reset(seed=0, options=opts)
        np.testing.assert_array_equal(s_raw, s_norm)
        for _ in range(3):
            s_raw = raw.step(a_norm.astype(np.float64) / layout.ACTION_SCALE - layout.ACTION_OFFSET)[0]
            s_norm = norm.step(a_norm)[0]
        np.testing.assert_array_equal(s_raw, s_norm)
        assert norm.observation_space.contains(s_norm) and np.isfinite(norm.observation_space.high).all()
        # the learner's facts: identity normaliser with unit bounds on the normalised env
        f = facts_of(norm)
        assert (f.n_s, f.n_a) == (197, 36) and np.all(f.a_std == 1) and np.all(f.a_min == -1)
    finally:
        raw.close()
        norm.close()


def test_env_facts_read_the_env_protocol():
    f = env_facts(EnvSpec("humanoid"))
    np.testing.assert_array_equal(f.a_mean, -layout.ACTION_OFFSET)
    np.testing.assert_array_equal(f.a_std, 1.0 / layout.ACTION_SCALE)
    np.testing.assert_array_equal(f.a_min, layout.ACTION_LOW)
    assert (f.n_s, f.n_a, f.dt) == (layout.STATE_SIZE, layout.ACTION_SIZE, 1.0 / 30.0)
    toy = env_facts(EnvSpec("toy", {}))
    assert np.all(toy.a_std == 1) and np.all(toy.a_max == 2)

    class Bare:
        dt = 0.1

        def close(self) -> None:
            pass

    with pytest.raises(ConfigError, match="lacks observation_size, action_size"):
        facts_of(Bare())  # type: ignore[arg-type]


def test_human_render_without_a_display_is_one_error(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the DISPLAY check is Linux's")
    with pytest.raises(ConfigError, match="needs a display"):
        HumanoidImitationEnv(render_mode="human")
