# Smoke profile: the smallest settings that still run every code path of every stage on the real
# humanoid (CI and `make demo`). Numbers here prove plumbing, not learning.
run: smoke
artifact_root: artifacts
seed: 0
iterations: 1
device: cpu

env:
  episode_seconds: 4

imitate:
  init: deepmimic:humanoid3d_walk
  total_samples: 1024
  checkpoint_every: 1
  ppo:
    batch_size: 512
    minibatch_size: 128
    critic_warmup_iters: 0
  sampler:
    n_workers: 2

# iteration >= 2 (pipeline -L 2): the iteration-1 planner commands h inside imitate's workers
command_planner:
  planner: {n_particles: 32, n_infer: 8, horizon: 20, u_bound: 1.5, n_paths_kept: 0}

collect:
  episodes: 4
  episode_seconds: 4
  workers: 2

fit_latent:
  epochs: 3
  batch_size: 32
  eval_every: 1
  eval_windows: 64
  checkpoint_every: 1
  plot_rollouts: 3
  plot_seconds: 2

evaluate:
  models: [dish]
  episodes: 1
  episode_s: 3
  planner: {n_particles: 64, horizon: 10}
  workers: 1  # a smoke episode (~0.5 CPU-s) is shorter than a worker's start-up (~4 CPU-s): in-process is faster

navigate:
  episodes: 1
  planner: {n_particles: 64, horizon: 10}
  workers: 1  # as evaluate's

pipeline:
  models: [dish]
  navigate: [{map: bugtrap}]
