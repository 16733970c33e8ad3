# Paper profile: DISH on the DeepMimic humanoid (Ha, Park et al., ICRA 2021).
# Every value not written here is the default of its pydantic model, which is the paper's /
# DeepMimic's value (see dishctl/config.py and each subpackage's config.py).
run: paper
artifact_root: artifacts
seed: 0
iterations: 2            # L = 2: DISH+ (L = 1 is DISH)
device: cpu              # cuda: the PPO update and the latent-model fit run on the GPU

env:
  clips: [walker/turn_left1.txt, walker/0walk_forward.txt, walker/turn_right1.txt]
  physics_hz: 240        # pybullet's DeepMimic port; the paper used 1200
  control_hz: 30
  episode_seconds: 20
  features: vel90        # the 90 velocity features in the heading frame (n_x = 90)

imitate:
  command_weights: [-1.0, 0.0, 1.0]   # h = w^T t at iteration 1
  init: deepmimic:humanoid3d_walk     # warm start from DeepMimic's own walk policy
  total_samples: 2000000
  checkpoint_every: 8
  seed: 1
  # DeepMimic's PPO defaults otherwise; these follow what was seen warm-starting the walk policy
  # (issue 4): DeepMimic's 0.05 exploration noise and SGD step make the gait collapse, so a small
  # noise, a small Adam step (10x for the new h weights) and 8 critic-only warm-up iterations.
  # Walker (issue 9): the env re-places the reference on the character every cycle (env
  # sync_root_pos, DeepMimic's default) and training counts a root rotation more than 90 deg off
  # the reference's as a fall (DeepMimic --enable_root_rot_fail); the ablation in
  # artifacts/reference/iter-1/imitate/MODEL_CARD.md kept both and rejected noise 0.05 + a
  # KL-adaptive step and command switching in training (the policy survives switching without it).
  root_rot_fail_deg: 90
  # the right-turn task drawn half the time (ablation E of artifacts/reference/README.md: the weak
  # task learns to turn like its clip at no cost to the others)
  task_weights: [1, 1, 2]
  eval_every: 10
  ppo:
    exploration: {noise_beg: 0.02, noise_end: 0.02, rate_beg: 1.0, rate_end: 0.2}
    actor_opt: {kind: adam, lr: 5.0e-6, momentum: 0.9, weight_decay: 5.0e-4}
    h_lr_scale: 10.0
    critic_warmup_iters: 8
  sampler: {backend: local, n_workers: 2, envs_per_worker: 2}

fit_latent:
  # noise_dt 1 (the paper's discrete prior: h and the noise on one scale) and no resampling in
  # the APIAE filter: with either missing the prior ignores h (artifacts/reference/README.md)
  apiae: {n_z: 3, n_h: 1, dt: 0.1, n_linear: 16, gen_hidden: 128, rnn_hidden: 8, noise_dt: 1, resample: false}
  epochs: 3000
  lr: 0.001
  # fitted to convergence: evaluate every 2 epochs (a DISH epoch of the reference rollouts is
  # ~30 s), stop after 8 evaluations without a 1e-3 relative gain, halve the lr after 3;
  # max_seconds only guards the 60-minute budget of a reference refit.
  eval_every: 2
  early_stop_patience: 8
  lr_schedule: plateau
  lr_patience: 3
  max_seconds: 3500

# u_bound: the planner never commands h outside the range the rollouts covered (collect.commands
# .h_max = 1.5): without it, it drove the reference policy to |h| >> 1 and the humanoid fell.
evaluate:
  models: [dish, shs, sas, zaz]
  planner: {n_particles: 1024, horizon: 50, u_bound: 1.5}
  controller: {replan_hz: 1.0}

# navigation plans 3 s ahead, not the paper's 5 s: the DISH model's open-loop root error grows to
# ~0.9 m at 5 s (issue 12), and on the clutter the walker crossed in 17 of 30 seeds at horizon 30
# against 10 of 30 at 50 (bug trap 28/30 and 29/30; benchmarks/navigate_ablation.py, iteration-2
# policy and model; artifacts/reference/README.md "Navigation planner settings"). The planner's
# temperature is NavigateConfig's (100).
navigate:
  planner: {n_particles: 1024, horizon: 30, u_bound: 1.5}
  controller: {replan_hz: 4.0}

# h inside iteration-2 sampling: 128 particles, one inference pass (plan quality unchanged,
# benchmarks/planner_sampling.py: 1.441 m at 128x1 against 1.419 at 128x4, s.e. 0.033)
command_planner:
  planner: {n_particles: 128, n_infer: 32, u_bound: 1.5, n_paths_kept: 0, infer_passes: 1}

pipeline:
  models: [dish, sas, shs, zaz]
  maps: [bugtrap, cluttered]
