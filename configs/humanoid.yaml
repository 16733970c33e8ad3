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
  total_samples: 2000000

fit_latent:
  apiae: {n_z: 3, n_h: 1, dt: 0.1, n_linear: 16, gen_hidden: 128, rnn_hidden: 8}
  epochs: 3000
  lr: 0.001

evaluate:
  planner: {n_particles: 1024, horizon: 50}
  controller: {replan_hz: 1.0}

navigate:
  planner: {n_particles: 1024, horizon: 50}
  controller: {replan_hz: 4.0}

pipeline:
  models: [dish, sas, shs, zaz]
  maps: [bugtrap, cluttered]
