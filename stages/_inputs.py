"""What several stages read, in one place: policies (by `POLICY_SOURCES`), internal models from
fit-latent artifacts, and the humanoid env of the evaluation stages."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dishctl.config import RunConfig
from dishctl.errors import ArtifactError, ConfigError
from dishctl.registry import parse_policy
from dishctl.store import Artifact, ArtifactKey
from stages._common import Need

MODEL_FILE = "model.pt"
ROLLOUTS_FILE = "rollouts.h5"
CHECKPOINT_FILE = "latest.pt"


def policy_need(run: str, iteration: int, policy: str | None, *, optional: bool = False) -> Need | None:
    """The imitate artifact a policy option reads: None for 'deepmimic:<name>', the artifact it names,
    or the run's imitate artifact of `iteration` when no policy is given."""
    if policy is not None and parse_policy(policy, allow=("deepmimic", "artifact")).source == "deepmimic":
        return None
    return Need(f"policy@{iteration}", policy or ArtifactKey(run, iteration, "imitate"), "imitate", optional=optional)


def policy_ref(policy: str | None, art: Artifact | None) -> str:
    """What `dishctl.rl.playback.load_policy` reads for a resolved policy option: its imitate
    artifact's checkpoint file, or the DeepMimic policy it names."""
    if art is None:
        assert policy is not None
        return policy
    return str(art.file(CHECKPOINT_FILE))


def policy_act(policy: str | None, art: Artifact | None) -> Any:
    """The policy function act(s, h) -> a of a resolved policy option (`policy_ref`)."""
    from dishctl.rl.playback import load_policy

    return load_policy(policy_ref(policy, art))


def model_file(art: Artifact) -> Path:
    """The internal-model file of a fit-latent artifact ('model.pt', else its only *.pt that is
    not a training checkpoint)."""
    files = list(art.manifest.get("files", {}))
    if MODEL_FILE in files:
        return art.file(MODEL_FILE)
    cands = [f for f in files if f.endswith(".pt") and not any(w in f for w in ("ckpt", "checkpoint", "state", "partial"))]
    if len(cands) == 1:
        return art.file(cands[0])
    raise ArtifactError(f"artifact {art.id}: no internal-model file ({MODEL_FILE}) among {sorted(files)}")


def load_internal_model(art: Artifact, kind: str, device: str) -> Any:
    """Load the model of a fit-latent artifact, insisting on its kind (ArtifactError otherwise)."""
    from dishctl.latent.io import load_model

    if art.stage != "fit-latent":
        raise ArtifactError(f"artifact {art.id} is a {art.stage!r} artifact, expected 'fit-latent'")
    return load_model(model_file(art), expect_kind=kind).to(device).eval()


def check_model_features(cfg: RunConfig, model: Any, what: str) -> Any:
    """The env must report the features `model` reads (ConfigError naming the setting otherwise);
    returns the model."""
    from dishctl.sim.features import check_step_window

    fs, env = model.meta.feature_set, cfg.env
    if fs != env.features:
        raise ConfigError(f"{what} reads feature set {fs!r} but env.features is {env.features!r}: pass --set env.features={fs}")
    check_step_window(fs, env.root_motion_steps, model.dt, env.control_hz, what)
    return model


def env_config(cfg: RunConfig, seconds: float) -> Any:
    """The run's EnvConfig, with episodes of at least `seconds` + 1 s."""
    from dishctl.configio import override

    return override(cfg.env, {"episode_seconds": max(float(cfg.env.episode_seconds), seconds + 1.0)})


def make_env(cfg: RunConfig, seconds: float) -> Any:
    """The humanoid env of the run, with episodes of at least `seconds` + 1 s."""
    from dishctl.rl.playback import c_stdout_to_stderr
    from dishctl.sim.env import HumanoidImitationEnv

    with c_stdout_to_stderr():
        return HumanoidImitationEnv(env_config(cfg, seconds))
