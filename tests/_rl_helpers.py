"""Shared configs of the RL tests: the cheap toy task with small networks."""

from dishctl.rl.config import ImitateConfig


def toy_config(**over) -> ImitateConfig:
    base = dict(
        env_kind="toy", total_samples=30_000, checkpoint_every=4, seed=3,
        network={"actor_hidden": [64, 64], "critic_hidden": [64, 64]},
        ppo={"batch_size": 1024, "minibatch_size": 128,
             "actor_opt": {"kind": "adam", "lr": 3e-3, "weight_decay": 0.0},
             "critic_opt": {"kind": "adam", "lr": 1e-3, "weight_decay": 0.0},
             "exploration": {"noise_beg": 0.2, "noise_end": 0.2, "rate_beg": 1.0, "rate_end": 1.0}},
        sampler={"backend": "inline", "n_workers": 2, "envs_per_worker": 4},
    )
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            base[k] = {**base[k], **v}
        else:
            base[k] = v
    return ImitateConfig.model_validate(base)
