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
  init: deepmimic:humanoid3d_walk     # warm start from DeepMimic's own walk policy (results.md 4a)
  # 12M samples from DeepMimic's walk to a walker that turns like its clips (the hand-made one had 13.3M)
  total_samples: 12000000
  checkpoint_every: 8
  seed: 1
  # DeepMimic's --enable_root_rot_fail: a root rotation 90 deg off the reference's is a fall (results.md 4b)
  root_rot_fail_deg: 90
  # the per-cycle root sync (DeepMimic's SyncKinCharNewCycle) is EnvConfig's default (results.md 4b)
  # the right-turn task drawn half the time: it learns to turn like its clip at no cost to the others (results.md 4c)
  task_weights: [1, 1, 2]
  eval_every: 10
  ppo:
    # DeepMimic's 0.05 noise and SGD step made the warm-started gait collapse: noise 0.02, Adam 5e-6,
    # 10x for the new h weights, 8 critic-only warm-up iterations (results.md 4a)
    exploration: {noise_beg: 0.02, noise_end: 0.02, rate_beg: 1.0, rate_end: 0.2}
    actor_opt: {kind: adam, lr: 5.0e-6, momentum: 0.9, weight_decay: 5.0e-4}
    h_lr_scale: 10.0
    critic_warmup_iters: 8
  sampler: {backend: local, n_workers: 2, envs_per_worker: 2}

fit_latent:
  # DISH's internal model at the paper's sizes; each departure is one line, its table in docs/results.md.
  apiae:
    n_z: 3
    n_h: 1
    dt: 0.1
    n_linear: 16
    gen_hidden: 128
    rnn_hidden: 8
    noise_dt: 10        # the prior carries h: at 1 (the paper's discrete form) it ignored the command (results.md 4d)
    resample: false     # no resampling inside the APIAE filter: with it the prior ignored h (results.md 4d)
    R: 1                # one path-integral pass, as the authors' code: 2.4x the windows/s, the same 5 s error (results.md 4f)
  # not the paper's ELBO alone: + 3000 nats per m^2 of the 5 s open-loop path error; ELBO-only 5 s error 1.02 m vs 0.38 (results.md 4e)
  objective: {kind: elbo+path, weight: 3000}
  # the from-scratch schedule that met recon <= 0.5 and a 5 s error below shs' in one run (scratch7; results.md 4f)
  epochs: 290
  lr: 0.001
  lr_schedule: cosine
  eval_every: 1
  checkpoint_every: 1
  open_loop_every: 1          # the held-out 1 s / 5 s root error in every curve row
  select_on: objective
  early_stop_on: objective
  early_stop_patience: 16
  early_stop_min_delta: 0.03       # 3% of |best objective|: 0.2% was within the epoch-to-epoch noise (results.md 4f)
  early_stop_min_delta_abs: 3      # or 3 nats, the smaller: a relative rule alone stopped a fit far from convergence
  num_threads: 2
  max_seconds: 4500                # guard only (75 min); the fit stops by its early-stopping rule

collect:
  episodes: 64
  episode_seconds: 20

# Table Comp1: the four models of every iteration, 10 episodes a task, one evaluation at the last iteration;
# the 1 s lead-in is EvaluateConfig's (results.md 4j). u_bound: the planner never commands h outside the range
# the rollouts covered (collect.commands.h_max = 1.5): it drove the policy to |h| >> 1 and it fell (results.md 4h)
evaluate:
  models: [dish, shs, sas, zaz]
  episodes: 10
  planner: {n_particles: 1024, horizon: 50, u_bound: 1.5}
  controller: {replan_hz: 1.0}

# navigation plans 3 s ahead, not the paper's 5 s: the model's open-loop root error grows to ~0.9 m at 5 s, and
# the clutter was crossed in 17 of 30 seeds at horizon 30 against 10 of 30 at 50 (results.md 4g);
# temperature 100 is NavigateConfig's. A 1 s running start, as evaluate's lead-in: the first plans infer the state
# from a real history (results.md 4j, 4k).
navigate:
  episodes: 10
  lead_in_s: 1.0
  planner: {n_particles: 1024, horizon: 30, u_bound: 1.5}
  controller: {replan_hz: 4.0}

# h inside iteration-2 sampling: 128 particles, one inference pass (plan quality unchanged at 128x1 against
# 128x4: 1.441 m vs 1.419, s.e. 0.033; results.md 4i)
command_planner:
  planner: {n_particles: 128, n_infer: 32, u_bound: 1.5, n_paths_kept: 0, infer_passes: 1}

# DISH+ (l >= 2) refines iteration 1's policy and model from their warm starts
later_iterations:
  imitate:
    total_samples: 1000000        # 1.0M samples with the planner in the loop (the shipped DISH+ policy's length)
  fit_latent:
    lr: 0.0005                    # half the step, from iteration 1's model (fit_latent.warm_start)
    epochs: 150
    max_seconds: 1800

# the pipeline: the three baselines beside DISH at iteration 1 (the ablation of Table Comp1), DISH+ alone at 2;
# navigation under the paper's reward and, as a reported variant, the map-aware geodesic goal distance
pipeline:
  models: [dish, sas, shs, zaz]
  later_models: [dish]
  navigate_models: [dish, shs]
  navigate:
    - {map: bugtrap, planners: [particle, greedy], goals: [euclidean, geodesic]}
    - {map: cluttered, planners: [particle], goals: [euclidean, geodesic]}
  # the example paths of `dishctl follow` (configs/paths/), with DISH+ at the last iteration
  paths: [s_curve, figure_eight, rounded_square]
