# The paper's strict values, for ablations: the recipe (humanoid.yaml) with each departure of its
# internal model and navigation put back to the paper's (Ha, Park et al. 2021) / the authors' code.
# What stays: the walker's training (the paper gives no recipe for a warm start from DeepMimic's walk)
# and the pipeline's list of stages.
extends: humanoid.yaml

fit_latent:
  apiae: {noise_dt: null, resample: true, R: 4}
  objective: {kind: elbo}
  epochs: 3000
  lr_schedule: constant
  early_stop_patience: null
  early_stop_min_delta_abs: null
  max_seconds: null

navigate:
  lead_in_s: 0.0
  planner: {horizon: 50}
