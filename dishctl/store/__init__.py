"""The versioned artifact store: every stage run reads and writes artifacts here.

Modules: `manifest` (layout names, key, id, digest, reading a manifest), `writer` (the atomic
`StageWriter`, the artifact and run locks, provenance), `query` (find, get, stale reasons,
listing), `maintenance` (verify, gc, restore, freeze), `payload` (tensor-only torch loading, HDF5
schema, the NaN check), `remedy` (the commands that make each stage's artifacts, registered by the
caller), `core` (`ArtifactStore`). The public names are imported here.

Layout (one folder per finished stage run)::

    <root>/<run>/iter-<l>/<stage>[-<variant>]/
        manifest.json      schema version, stage, resolved config + hash, inputs (id + digest),
                           files (sha256, bytes), package version, git commit, seed, times, metrics
        ...payload         HDF5 datasets, torch checkpoints (tensors only), CSV logs, plots
    <root>/<run>/iter-<l>/.partial-<stage>[-<variant>]/
        work in progress: resumable scratch of an unfinished run; never listed as complete

Artifact ids are the relative path `<run>/iter-<l>/<stage>[-<variant>]`.

How a stage uses it (`stages/*.py`)::

    key = ArtifactKey(run=cfg.run, iteration=l, stage="fit-latent", variant="dish")
    inputs = [store.get(ArtifactKey(cfg.run, l, "collect-rollouts"))]      # ArtifactError if absent
    done = store.up_to_date(key, stage_cfg, inputs)                        # -> Artifact | None
    if done and not force: return done                                     # "up to date"
    with store.writer(key, stage_cfg, inputs, seed=cfg.seed, force=force) as w:
        ... write payload files into w.dir (may already hold a previous partial attempt) ...
        w.metrics.update(elbo=..., recon_rms=...)
    return w.artifact                                                      # complete after the block

The writer renames `.partial-*` to the final folder only when the block exits without an exception,
so a killed or interrupted stage never leaves something that looks complete; its partial folder is
kept (not deleted) so long work can resume from checkpoints inside it.
Loading never runs code: `load_torch` uses `torch.load(weights_only=True)`; YAML uses safe_load.
"""

from dishctl.store.core import ArtifactStore
from dishctl.store.manifest import FROZEN, MANIFEST, MANIFEST_SCHEMA, Artifact, ArtifactKey, Entry, file_problem, sha256_file
from dishctl.store.payload import check_h5_schema, check_payload, load_torch, torch_load_problem
from dishctl.store.remedy import MAKE_COMMANDS, make_command, register_make_command
from dishctl.store.writer import StageWriter, git_commit, invocation

__all__ = [
    "FROZEN", "MAKE_COMMANDS", "MANIFEST", "MANIFEST_SCHEMA", "Artifact", "ArtifactKey", "ArtifactStore", "Entry",
    "StageWriter", "check_h5_schema", "check_payload", "file_problem", "git_commit", "invocation", "load_torch",
    "make_command", "register_make_command", "sha256_file", "torch_load_problem",
]
