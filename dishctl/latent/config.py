"""Config models of the latent subpackage: the APIAE internal model, the fit loop, rollout collection.

Defaults are the paper's (App. "Training internal models") and, where the paper is silent, the
authors' public APIAE code (update rate 0.1, Adam 1e-3, resampling below ESS 0.3 L, p0 variance 10).
"""

from __future__ import annotations

from typing import Annotated, Literal, Optional, Union

from pydantic import Field, model_validator

from dishctl._base import EXECUTION, StrictModel
from dishctl.registry import DISH, MODELS

PAPER_R = 4  # path-integral passes of the paper's DISH fits (DESIGN.md; the authors' code runs 1)


class APIAEConfig(StrictModel):
    """The DISH internal model: latent SDE + Gaussian generative net + backward-RNN inference."""

    n_z: int = Field(3, gt=0, description="Latent state dimension (paper: 3).")
    n_h: int = Field(1, gt=0, description="Command dimension; also the control/noise dimension of the SDE (paper: 1).")
    K: int = Field(10, ge=2, description="Time steps per training window (paper: 10).")
    L: int = Field(32, ge=1, description="Sampled latent trajectories per window (paper: 32).")
    R: int = Field(PAPER_R, ge=1, description="Path-integral passes; R-1 adaptations (paper: 4). A fit at fewer "
                   "also reports its held-out ELBO at 4 (`held_elbo_r4`), the adaptations run at evaluation.")
    dt: float = Field(0.1, gt=0, description="Model time step in seconds (paper: 0.1).")
    noise_dt: float | None = Field(
        None, gt=0, description="Variance of the SDE's noise increment per step, in units of the command: "
        "None = dt (the Euler form of the authors' code: dw ~ N(0, dt), so one step's noise is N(0, 1/dt) "
        "against h); 1.0 = the paper's discrete Eq. (prior), z' = f(z) + sigma(z)(h + w), w ~ N(0, I), "
        "where h and the noise have the same scale and a posterior control u costs |u|^2/2 per step.")
    likelihood_weight: float = Field(
        1.0, gt=0, le=1, description="Weight of the generative log-likelihood in the particle weights and the "
        "ELBO (the authors' DISH code: taus = 0.1): below 1 it tempers the reconstruction term, so a posterior "
        "control u is dearer against it and the prior has to carry the command.")
    root_motion_weight: float = Field(
        1.0, gt=0, le=1000, description="Weight of the root-motion features' terms (v_fwd, v_left, yaw rate) in the "
        "generative log-likelihood, every other feature's being 1 (1 = the paper's likelihood). The planner reads "
        "only the root motion, which is 3 of n_x features; above 1 the fit spends the 3-D latent on it as if "
        "each root-motion column were observed that many times. Not the paper's: hashed only when set off 1.")
    command_scale: float = Field(
        1.0, gt=0, description="The command enters the SDE as command_scale * h (the authors' DISH code: "
        "u_ratio = 2.0), in training and in planning alike; the noise keeps its scale.")
    n_linear: int = Field(16, ge=1, description="Linear models mixed by the softmax of the dynamics net.")
    gen_hidden: int = Field(128, gt=0, description="tanh units of the generative net z -> (mean, log-std).")
    rnn_hidden: int = Field(8, gt=0, description="tanh units of the backward inference RNN.")
    update_rate: float = Field(0.1, gt=0, le=1, description="Step of the path-integral update of q0 mean and u.")
    ess_threshold: float = Field(0.3, gt=0, le=1, description="Resample when ESS < ess_threshold * L.")
    resample: bool = Field(True, description="Resample particles when the ESS drops (authors' 'af' mode).")
    p0_var: float = Field(10.0, gt=0, description="Variance of the isotropic latent prior p0 = N(0, p0_var I).")
    init_A: float = Field(-1.0, description="Initial A = init_A * I of every linear model.")
    init_sigma: float = Field(0.01, description="Initial entries of sigma (n_z x n_h) of every linear model.")
    log_std_min: float = Field(-5.0, description="Floor of the generative log-std (normalised units).")
    grad_row_tol: float = Field(
        1e-12, ge=0, lt=1e-6, description="Particles whose upstream gradient is at most this fraction of the "
        "largest are left out of the generative net's backward (row-sparse; the gradient is unchanged to "
        "fp32 round-off); 0 = dense backward.")
    adapt_grad: Literal["full", "envelope"] = Field(
        "full",
        description="'full': backpropagate through the R-1 adaptations (authors); 'envelope': treat the "
        "adaptation increments as constants (cheaper; exact at the optimum of u by the envelope theorem).",
    )


class BaselineConfig(StrictModel):
    """Ablation baselines sas', shs', zaz' (paper App. "Training internal models", Table base)."""

    n_linear: int = Field(16, ge=1, description="Linear models of the locally linear transition net (as DISH).")
    gen_hidden: int = Field(128, gt=0, description="tanh units of the zaz' encoder and decoder (as DISH).")
    n_z: int = Field(3, gt=0, description="zaz' latent dimension (as DISH).")
    init_A: float = Field(-1.0, description="Initial A = init_A * I of the transition models (as DISH).")
    init_sigma: float = Field(0.01, description="Initial entries of the input matrix of the transition models.")
    vae_beta: float = Field(1.0, gt=0, description="Weight of the KL term of the zaz' VAE.")


class ElboObjective(StrictModel):
    """Minus the paper's ELBO (Eq. elbo), nats per window."""

    kind: Literal["elbo"] = "elbo"


class ElboPathObjective(StrictModel):
    """Not the paper's objective: minus the ELBO plus `weight` nats per m^2 of the open-loop path loss
    (`dishctl.latent.pathloss`): the squared planar root-position error over `horizon_s`, the state
    inferred from the K frames before each start and rolled out without noise under the recorded
    commands, i.e. the path the planner reads."""

    kind: Literal["elbo+path"] = "elbo+path"
    weight: float = Field(3000.0, gt=0, description="Nats per m^2 of path MSE added to minus the ELBO.")
    horizon_s: float = Field(5.0, gt=0, description="Seconds each path-loss start is rolled out over (the "
                             "planner's horizon: 5 s).")
    start_every_s: float = Field(0.5, gt=0, description="Spacing of the path-loss starts along each episode.")
    starts: int = Field(256, ge=1, description="Path-loss starts drawn per optimiser step (split across the shards "
                        "like the windows).")


#: The registered objectives of a fit, by the name a profile selects them with (`objective.kind`).
OBJECTIVES: dict[str, type[StrictModel]] = {"elbo": ElboObjective, "elbo+path": ElboPathObjective}
Objective = Annotated[Union[ElboObjective, ElboPathObjective], Field(discriminator="kind")]


class FitLatentConfig(StrictModel):
    """The `fit-latent` stage: which model, how long, how to evaluate."""

    model: Annotated[str, MODELS.validator()] = Field(DISH, description="Internal model to fit.")
    apiae: APIAEConfig = Field(default_factory=APIAEConfig, description="DISH model settings.")
    baseline: BaselineConfig = Field(default_factory=BaselineConfig, description="Baseline settings.")
    epochs: int = Field(3000, ge=1, description="Passes over the training windows (authors: 3000).")
    max_seconds: Optional[float] = Field(None, gt=0, json_schema_extra=EXECUTION, description="Guard only: stop after this wall time "
                                         "(None: no limit); convergence is judged by early stopping.")
    batch_size: int = Field(128, ge=1, description="Windows per optimiser step.")
    lr: float = Field(1e-3, gt=0, description="Adam learning rate (authors: 1e-3).")
    grad_clip: Optional[float] = Field(100.0, gt=0, description="Clip the global gradient norm (None: off).")
    holdout_fraction: float = Field(0.1, ge=0, lt=1, description="Fraction of episodes held out for evaluation.")
    max_windows: Optional[int] = Field(None, ge=1, description="Use at most this many training windows.")
    eval_every: int = Field(10, ge=1, description="Evaluate held-out ELBO / reconstruction every N epochs.")
    eval_windows: int = Field(512, ge=1, description="Held-out windows used per evaluation.")
    checkpoint_every: int = Field(50, ge=1, description="Write a resumable checkpoint every N epochs.")
    early_stop_patience: Optional[int] = Field(
        10, ge=1, description="Stop when the held-out objective (DISH: ELBO; baselines: their held-out loss) "
        "has not improved by early_stop_min_delta for this many evaluations; the best evaluated weights are "
        "kept (None: run all epochs).")
    early_stop_min_delta: float = Field(
        1e-3, ge=0, description="Improvement that counts, relative to |best held-out objective| (1e-3 of a "
        "-1000 nats/window ELBO is 1 nat).")
    early_stop_min_delta_abs: Optional[float] = Field(
        None, gt=0, description="When set, an improvement of the held-out objective also counts when it beats the "
        "best by this much, in the objective's own units (DISH: nats a window): the smaller of the two tolerances "
        "applies, to early stopping and to the plateau schedule. A relative rule alone asks a fit far from "
        "convergence (|objective| of hundreds) for tens of nats an evaluation. The selection metric "
        "(select_on=root_err_5s, metres) keeps the relative rule.")
    lr_schedule: Literal["plateau", "cosine", "constant"] = Field(
        "plateau", description="'plateau': multiply the lr by lr_factor after lr_patience evaluations without "
        "improvement (same test as early stopping); 'cosine': cosine decay from lr to lr_min over `epochs`.")
    lr_factor: float = Field(0.5, gt=0, lt=1, description="Factor of a plateau lr reduction.")
    lr_patience: int = Field(3, ge=0, description="Evaluations without improvement before a plateau lr reduction.")
    lr_min: float = Field(1e-5, ge=0, description="Floor of the learning rate.")
    warm_start: bool = Field(
        True, description="At iteration l >= 2, start from the iteration l-1 model of the same kind (its weights "
        "and feature normalisation) instead of a fresh initialisation; no effect at l = 1.")
    num_threads: int = Field(2, ge=1, description="CPU threads of the fit: each batch is split into this many "
                             "shards computed in parallel, one torch intra-op thread each.")
    shard_workers: Literal["processes", "threads"] = Field(
        "processes", json_schema_extra=EXECUTION, description="How the num_threads shards of a batch run: in worker processes sharing the "
        "model's memory (scales with the cores) or in threads of this process (no processes to start; the "
        "APIAE's small ops serialise on the interpreter lock). The same numbers up to fp32 summation order, so "
        "not part of the artifact's config hash.")
    device: str = Field("cpu", description="Torch device (cpu, cuda).")
    matmul_precision: Literal["fp32", "bf16"] = Field(
        "fp32", description="CPU fp32 matmuls computed in bf16 by oneDNN (fp32 in/out; ~2x faster matmuls on "
        "CPUs with AMX/AVX512-BF16, ~0.3% relative error); fp32 = exact.")
    seed: int = Field(0, description="Seed of initialisation, shuffling and sampling.")
    gait_hz: float = Field(1.0 / 1.2333, gt=0, description="Gait frequency [Hz] of the latent-structure number "
                           "(walker clips: one 38-frame cycle at 30 fps = 1.233 s).")
    quality_particles: int = Field(32, ge=1, description="Particles of the open-loop root-path predictions.")
    open_loop_history: Optional[int] = Field(
        None, ge=2, description="Model steps of history the open-loop root-error metric infers the state from "
        "(None: apiae.K). The planner infers from its `history_steps` (10), so a model fitted on longer windows "
        "is judged with 10 here, the way the planner uses it.")
    open_loop_every: Optional[int] = Field(
        None, ge=1, description="Also compute the held-out open-loop root error (1 s, 5 s; `open_loop_history` "
        "frames of history, `quality_particles` particles, starts every 2 s) at every N-th evaluation, into the "
        "curve as held_root_err_1s / held_root_err_5s (None: only at the end).")
    select_on: Literal["objective", "root_err_5s"] = Field(
        "objective", description="What chooses the kept weights and drives early stopping: 'objective' = the "
        "held-out objective (DISH: ELBO); 'root_err_5s' = the held-out open-loop root error at 5 s, what the "
        "planner needs (needs open_loop_every; the lr plateau schedule still follows the objective).")
    early_stop_on: Literal["select", "objective"] = Field(
        "select", description="What early stopping waits on: 'select' = the selection metric (select_on); "
        "'objective' = the held-out objective (DISH: ELBO), so the fit runs until the ELBO stops rising while "
        "the kept weights are still the best by select_on.")
    objective: Objective = Field(
        default_factory=lambda: ElboObjective(), description="What the fit minimises, a registered kind selected by "
        "name (`OBJECTIVES`): 'elbo' = minus the paper's ELBO; 'elbo+path' = minus the ELBO plus the open-loop path "
        "loss (DISH only). The held-out objective (early stopping, lr schedule, selection) is the same sum.")
    plot_rollouts: int = Field(9, ge=1, description="Open-loop model rollouts drawn in the rollout plot.")
    plot_seconds: float = Field(5.0, gt=0, description="Length of each plotted open-loop rollout.")
    plot_h: list[float] = Field(default_factory=lambda: [-1.0, -0.5, 0.0, 0.5, 1.0],
                                description="Constant commands of the plotted open-loop rollouts.")

    @model_validator(mode="after")
    def _selection_needs_open_loop(self) -> "FitLatentConfig":
        if self.select_on == "root_err_5s" and self.open_loop_every is None:
            raise ValueError("select_on 'root_err_5s' needs open_loop_every (how often to compute it)")
        if self.path_loss is not None and self.model != DISH:
            raise ValueError(f"objective 'elbo+path' is for the DISH model only (this fit is {self.model!r})")
        return self

    @property
    def path_loss(self) -> "ElboPathObjective | None":
        """The path-loss settings when the objective adds it, else None."""
        return self.objective if isinstance(self.objective, ElboPathObjective) else None


class CommandScheduleConfig(StrictModel):
    """Random command schedule of a rollout (see `dishctl.latent.commands`)."""

    h_max: float = Field(1.5, gt=0, description="|h| bound; > 1 goes beyond the trained range [-1, 1].")
    p_piecewise: float = Field(0.5, ge=0, le=1, description="Fraction of episodes with piecewise-constant h (else smooth).")
    hold_seconds: tuple[float, float] = Field((1.0, 4.0), description="Min/max hold of a piecewise-constant level.")
    p_task_level: float = Field(0.3, ge=0, le=1, description="Chance a piecewise level is exactly -1, 0 or +1.")
    n_sines: int = Field(3, ge=1, description="Sinusoids summed in a smooth schedule.")
    period_seconds: tuple[float, float] = Field((2.0, 12.0), description="Min/max period of the smooth sinusoids.")

    @model_validator(mode="after")
    def _ranges(self) -> "CommandScheduleConfig":
        for name in ("hold_seconds", "period_seconds"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must satisfy 0 < min <= max, got {lo, hi}")
        return self


class CollectConfig(StrictModel):
    """The `collect-rollouts` stage."""

    episodes: int = Field(64, ge=1, description="Rollouts to collect.")
    episode_seconds: float = Field(20.0, gt=0, le=3600, description="Maximum rollout length (DeepMimic: 20 s; at most an hour).")
    workers: int = Field(2, ge=1, description="Worker processes running the simulation.")
    feature_set: str = Field("vel90", description="Model features stored with the states (dishctl.sim.features).")
    model_dt: float = Field(0.1, gt=0, description="Model step; windows take every (model_dt * control_hz)-th step.")
    K: int = Field(10, ge=2, description="Window length in model steps.")
    window_hop: int = Field(3, ge=1, description="Control steps between consecutive window starts.")
    commands: CommandScheduleConfig = Field(default_factory=CommandScheduleConfig, description="Command schedule.")
    compression: Literal["gzip", "lzf", "none"] = Field("gzip", description="HDF5 compression filter.")
    chunk_rows: int = Field(1024, ge=16, description="HDF5 chunk length in control steps.")
    seed: int = Field(0, description="Seed of commands and episode resets.")
