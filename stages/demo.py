"""`dishctl demo`: the shipped reference escaping the bug trap, in one navigation episode.

Reads: <artifacts>/reference/iter-2/imitate (the DISH+ policy) and reference/iter-2/fit-latent-dish (its
internal model), iteration 1's pair (DISH) where iteration 2's is missing, as inputs by id: their files are
verified by digest and nothing under the reference changes (an older config schema there does not matter).
Writes: <artifacts>/demo/iter-<l>/navigate-bugtrap-particle-dish/ (navigate.png; navigate.mp4 with --video),
a `navigate` artifact whose manifest records both reference artifacts as its inputs.

The episode is the reference navigation's episode 0 (the same seed: the profile's run seed 0 and iteration l
give the stage seed the reference ran with), which escaped the trap there.
"""

from __future__ import annotations

from typing import Any

from dishctl.config import RunConfig
from dishctl.configio import override
from dishctl.errors import ArtifactError
from dishctl.registry import DISH, PARTICLE
from dishctl.store import ArtifactKey, ArtifactStore
from stages import navigate
from stages._common import ProgressFn, StageResult, no_progress

REFERENCE = "reference"
RUN = "demo"
MAP = "bugtrap"
VIDEO_FPS = 15


def reference_iteration(store: ArtifactStore, reference: str = REFERENCE) -> int:
    """The last iteration of `reference` that ships both its policy and its DISH model: 2 (DISH+), else 1."""
    for l in (2, 1):
        if all(store.find(k) is not None for k in (ArtifactKey(reference, l, "imitate"), ArtifactKey(reference, l, "fit-latent", DISH))):
            return l
    raise ArtifactError(f"{store.root / reference}: neither iter-2 nor iter-1 holds both imitate and fit-latent-{DISH} "
                        "(the shipped reference; `git checkout -- artifacts/reference` restores it)")


def run(cfg: RunConfig, store: ArtifactStore, *, video: bool = False, map_name: str = MAP, reference: str = REFERENCE,
        progress: ProgressFn = no_progress) -> StageResult:
    """One episode of `navigate` under the scratch run 'demo' with the reference's policy and model
    (`cfg`: the profile it plans with, configs/humanoid.yaml in the CLI; its run and episodes are the demo's)."""
    l = reference_iteration(store, reference)
    # a video at 15 fps: pybullet's camera costs ~0.13 s of CPU a frame, and 30 fps would add ~80 s to a demo of minutes
    cfg = override(cfg, {"run": RUN, "navigate.episodes": 1, "navigate.video_fps": VIDEO_FPS if video else None})
    opts: dict[str, Any] = {"map_name": map_name, "policy": ArtifactKey(reference, l, "imitate").id,
                            "model_artifact": ArtifactKey(reference, l, "fit-latent", DISH).id}
    if video:  # rendered into the artifact; navigate copies it elsewhere only when asked to
        key = navigate.STAGE.key(cfg.at_iteration(l), l, navigate.STAGE.opts(opts))
        opts["video"] = store.root / key.id / "navigate.mp4"
    res = navigate.run(cfg, store, iteration=l, progress=progress, **opts)
    lines = [f"the shipped reference, {reference}/iter-{l} ({'DISH+' if l == 2 else 'DISH'}: its policy and internal model, "
             f"read only), one episode, seed {res.artifact.manifest['seed']}"]
    own = store.find(ArtifactKey(reference, l, "navigate", f"{map_name}-{PARTICLE}-{DISH}"))
    if own is not None and own.metrics.get("episodes"):
        lines.append(f"the reference's own {own.id}: {own.metrics.get('successes')}/{own.metrics['episodes']} episodes reached the goal")
    # where the picture is, also when the artifact was up to date (navigate says so only when it ran)
    lines.append(f"plot: {res.artifact.path / 'navigate.png'}")
    if (res.artifact.path / "navigate.mp4").is_file():
        lines.append(f"video: {res.artifact.path / 'navigate.mp4'}")
    res.summary["lines"] = lines
    return res
