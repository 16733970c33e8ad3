"""DeepMimic's own PPO policies (pybullet_data ``data/policies/humanoid3d/*.ckpt``) as torch modules.

The checkpoints are TensorFlow bundles written by DeepMimic's ``PPOAgent`` (read here with
`dishctl.rl.tfbundle`, no TensorFlow needed). Variables and what they mean, from the DeepMimic
learning code (``pg_agent.py``, ``tf_normalizer.py``, ``tf_util.fc_net``, ``nets/fc_2layers_1024units``):

* ``agent/main/actor/{0,1}/dense/{kernel,bias}``: the hidden layers 197 -> 1024 -> 512, both ReLU
  (``fc_net`` leaves its last layer linear and ``build_net`` applies the ReLU after it);
  ``agent/main/actor/dense/*``: the linear output 512 -> 36 giving the *normalised* action mean.
  TF kernels are stored (in, out); torch wants (out, in), hence the transposes below.
* ``agent/main/critic/...``: the same trunk with a 512 -> 1 output giving the normalised value.
* ``agent/resource/{s,a,val}_norm/{mean,std,count}`` (and ``*_ph`` feed buffers, unused):
  normalisers with ``normalize(x) = (x - mean) / std`` (clip is infinite for all three) and
  ``unnormalize(x_norm) = x_norm * std + mean``.

So the actor is  a = a_std * f(( s - s_mean) / s_std) + a_mean, where for the action normaliser
mean = -action_offset and std = 1 / action_scale of the DeepMimic character (``a_norm.set_mean_std``
in ``tf_agent._build_normalizers``), i.e. ``a`` is in raw DeepMimic action units (PD targets:
angle-axis for spherical joints, angles for revolute ones). The critic is
V = val_std * g((s - s_mean) / s_std) + val_mean (val_mean = val_std = 10 for discount 0.95:
the value range [0, 1/(1-0.95)] mapped to [-1, 1]).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from dishctl.errors import ArtifactError, ConfigError
from dishctl.registry import DEEPMIMIC_PREFIX
from dishctl.rl.tfbundle import TensorBundle

__all__ = [
    "POLICY_PREFIX",
    "policy_dir",
    "list_policies",
    "checkpoint_prefix",
    "load_tensors",
    "warm_start_tensors",
    "DeepMimicActor",
    "DeepMimicCritic",
    "load_actor",
    "load_critic",
]

POLICY_PREFIX = DEEPMIMIC_PREFIX  # the policy source of dishctl.registry.POLICY_SOURCES
N_S = 197  # DeepMimic humanoid state
N_A = 36  # DeepMimic humanoid action (PD targets of the 12 joints' 36 parameters)
HIDDEN = (1024, 512)

_SCOPES = {"actor": "agent/main/actor", "critic": "agent/main/critic"}
_NORMS = {"s": "agent/resource/s_norm", "a": "agent/resource/a_norm", "val": "agent/resource/val_norm"}


def policy_dir() -> Path:
    """pybullet_data's folder of DeepMimic humanoid policies."""
    import pybullet_data  # local: only needed to locate the shipped files

    return Path(pybullet_data.getDataPath()) / "data" / "policies" / "humanoid3d"


def list_policies() -> list[str]:
    """Names of the shipped checkpoints, e.g. ['humanoid3d_backflip', ..., 'humanoid3d_walk']."""
    return sorted(p.name[: -len(".ckpt.index")] for p in policy_dir().glob("*.ckpt.index"))


def checkpoint_prefix(spec: str | Path) -> Path:
    """Resolve 'deepmimic:humanoid3d_walk', 'humanoid3d_walk' or a path prefix ('x/y.ckpt') to the
    checkpoint prefix (the path without '.index')."""
    text = str(spec)
    if text.startswith(POLICY_PREFIX):
        text = text[len(POLICY_PREFIX) :]
    candidate = Path(text)
    if Path(f"{candidate}.index").is_file():
        return candidate
    if candidate.suffix == ".index" and candidate.is_file():
        return candidate.with_suffix("")
    name = text[: -len(".ckpt")] if text.endswith(".ckpt") else text
    shipped = policy_dir() / f"{name}.ckpt"
    if Path(f"{shipped}.index").is_file():
        return shipped
    raise ConfigError(
        f"policy {spec!r}: no DeepMimic checkpoint of that name in {policy_dir()} "
        f"(available: {', '.join(list_policies())}) and no '{text}.index' file"
    )


def _dense(bundle: TensorBundle, scope: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight (out, in), bias (out,)) of one TF dense layer."""
    kernel = bundle.read(f"{scope}/dense/kernel")  # (in, out)
    bias = bundle.read(f"{scope}/dense/bias")
    return torch.from_numpy(np.ascontiguousarray(kernel.T)), torch.from_numpy(bias)


def load_tensors(spec: str | Path, verify: bool = True) -> dict[str, torch.Tensor]:
    """The checkpoint as plain float32 tensors (torch layout).

    Keys: ``actor.{0,1,2}.{weight,bias}`` (weights (out, in): (1024, 197), (512, 1024), (36, 512)),
    ``critic.{0,1,2}.{weight,bias}`` (last (1, 512)), ``s_mean``/``s_std`` (197,), ``a_mean``/
    ``a_std`` (36,) (a = a_norm * a_std + a_mean), ``val_mean``/``val_std`` (1,), ``s_count`` (1,)
    int64 (samples behind the state normaliser, for carrying on its running average).
    """
    prefix = checkpoint_prefix(spec)
    bundle = TensorBundle(prefix, verify=verify)
    out: dict[str, torch.Tensor] = {}
    for net, scope in _SCOPES.items():
        layers = [f"{scope}/0", f"{scope}/1", scope]
        for i, layer in enumerate(layers):
            if f"{layer}/dense/kernel" not in bundle.entries:
                raise ArtifactError(f"{prefix}.index: no variable {layer}/dense/kernel (not a DeepMimic PPO checkpoint?)")
            out[f"{net}.{i}.weight"], out[f"{net}.{i}.bias"] = _dense(bundle, layer)
    for key, scope in _NORMS.items():
        out[f"{key}_mean"] = torch.from_numpy(bundle.read(f"{scope}/mean")).float()
        out[f"{key}_std"] = torch.from_numpy(bundle.read(f"{scope}/std")).float()
    out["s_count"] = torch.from_numpy(bundle.read(f"{_NORMS['s']}/count").astype(np.int64))
    _check_shapes(out, prefix)
    return out


def _check_shapes(t: dict[str, torch.Tensor], prefix: Path) -> None:
    expected = {
        "actor.0.weight": (HIDDEN[0], N_S), "actor.1.weight": (HIDDEN[1], HIDDEN[0]), "actor.2.weight": (N_A, HIDDEN[1]),
        "critic.0.weight": (HIDDEN[0], N_S), "critic.1.weight": (HIDDEN[1], HIDDEN[0]), "critic.2.weight": (1, HIDDEN[1]),
        "s_mean": (N_S,), "s_std": (N_S,), "a_mean": (N_A,), "a_std": (N_A,), "val_mean": (1,), "val_std": (1,),
    }  # fmt: skip
    for key, shape in expected.items():
        if tuple(t[key].shape) != shape:
            raise ArtifactError(f"{prefix}.index: {key} has shape {tuple(t[key].shape)}, expected {shape} (humanoid3d 197-1024-512-36)")


def warm_start_tensors(spec: str | Path, n_h: int = 1) -> dict[str, torch.Tensor]:
    """`load_tensors` with the actor's and critic's first layers extended to take (s_norm, h).

    ``actor.0.weight`` / ``critic.0.weight`` become (1024, 197 + n_h) with zero columns for h, so at
    initialisation the network ignores the command and reproduces DeepMimic's policy exactly.
    The input order is [normalised s (197), h (n_h)]; h is not normalised.
    """
    t = load_tensors(spec)
    for net in ("actor", "critic"):
        w = t[f"{net}.0.weight"]
        t[f"{net}.0.weight"] = torch.cat([w, w.new_zeros(w.shape[0], n_h)], dim=1)
    return t


def _mlp(n_in: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(n_in, HIDDEN[0]), nn.ReLU(), nn.Linear(HIDDEN[0], HIDDEN[1]), nn.ReLU(), nn.Linear(HIDDEN[1], n_out)
    )


def _load_mlp(mlp: nn.Sequential, t: dict[str, torch.Tensor], net: str) -> None:
    linears = [m for m in mlp if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for i, lin in enumerate(linears):
            lin.weight.copy_(t[f"{net}.{i}.weight"])
            lin.bias.copy_(t[f"{net}.{i}.bias"])


class DeepMimicActor(nn.Module):
    """DeepMimic's deterministic actor: a = a_std * MLP((s - s_mean) / s_std) + a_mean.

    `forward(s (B, 197)) -> a (B, 36)`, the mean action in raw DeepMimic units (the PD-target
    parameters the environment's `step` takes). `forward_norm` gives the normalised mean action.
    """

    # Normaliser buffers, registered in __init__.
    s_mean: torch.Tensor
    s_std: torch.Tensor
    a_mean: torch.Tensor
    a_std: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        self.mlp = _mlp(N_S, N_A)
        self.register_buffer("s_mean", torch.zeros(N_S))
        self.register_buffer("s_std", torch.ones(N_S))
        self.register_buffer("a_mean", torch.zeros(N_A))
        self.register_buffer("a_std", torch.ones(N_A))

    @classmethod
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> "DeepMimicActor":
        actor = cls()
        _load_mlp(actor.mlp, t, "actor")
        for key in ("s_mean", "s_std", "a_mean", "a_std"):
            getattr(actor, key).copy_(t[key])
        return actor

    def forward_norm(self, s: torch.Tensor) -> torch.Tensor:
        """(B, 197) raw state -> (B, 36) normalised action mean."""
        return self.mlp((s - self.s_mean) / self.s_std)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """(B, 197) raw state -> (B, 36) mean action in DeepMimic units."""
        return self.forward_norm(s) * self.a_std + self.a_mean

    @torch.no_grad()
    def act(self, s: np.ndarray) -> np.ndarray:
        """numpy (197,) -> (36,) float64, for stepping an environment."""
        x = torch.as_tensor(np.asarray(s, dtype=np.float32)).reshape(1, N_S)
        return self.forward(x)[0].double().numpy()


class DeepMimicCritic(nn.Module):
    """DeepMimic's critic: V(s) = val_std * MLP((s - s_mean) / s_std) + val_mean, (B, 197) -> (B,)."""

    # Normaliser buffers, registered in __init__.
    s_mean: torch.Tensor
    s_std: torch.Tensor
    val_mean: torch.Tensor
    val_std: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        self.mlp = _mlp(N_S, 1)
        self.register_buffer("s_mean", torch.zeros(N_S))
        self.register_buffer("s_std", torch.ones(N_S))
        self.register_buffer("val_mean", torch.zeros(1))
        self.register_buffer("val_std", torch.ones(1))

    @classmethod
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> "DeepMimicCritic":
        critic = cls()
        _load_mlp(critic.mlp, t, "critic")
        for key in ("s_mean", "s_std", "val_mean", "val_std"):
            getattr(critic, key).copy_(t[key])
        return critic

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        v_norm = self.mlp((s - self.s_mean) / self.s_std)[:, 0]  # (B,)
        return v_norm * self.val_std + self.val_mean


def load_actor(spec: str | Path = "deepmimic:humanoid3d_walk") -> DeepMimicActor:
    """The converted DeepMimic actor of a shipped checkpoint name or a checkpoint prefix."""
    return DeepMimicActor.from_tensors(load_tensors(spec)).eval()


def load_critic(spec: str | Path = "deepmimic:humanoid3d_walk") -> DeepMimicCritic:
    return DeepMimicCritic.from_tensors(load_tensors(spec)).eval()
