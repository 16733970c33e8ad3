"""The stage contract: what a stage declares, and the one runner every stage goes through.

A stage module declares one `Stage` (as its module-level `STAGE`) and nothing else is needed for
it to become a CLI command and a step of `dishctl pipeline` (DVC's `dvc.yaml` stages, in Python):

    STAGE = Stage(
        name="fit-latent", section="fit_latent", summary="Fit the internal model ...",
        key=lambda cfg, l, o: ArtifactKey(cfg.run, l, "fit-latent", o["model"]),
        inputs=_inputs,          # (cfg, l, opts) -> [Need(...)], including iteration l-1's artifacts
        prepare=_prepare,        # Ctx -> Prepared(identity config, inputs in manifest order)
        body=_body,              # (Ctx, StageWriter) -> summary lines; writes the payload
        options=(Option("model", "--model", "dish", help=...),),
        pipeline=lambda cfg, L: [(l, {"model": m}) for l in range(1, L + 1) for m in cfg.pipeline.fitted(l)],
    )

`run_stage` does the rest in one order for every stage: resolve the declared inputs (a missing one
is an `ArtifactError` naming it and how to make it), let the stage build its identity config,
reuse the artifact when it is up to date, otherwise say why it runs again (which config keys or
which input changed), open the store's writer and run the body. A stage knows no physics and no
maths; it calls the library.
"""

from __future__ import annotations

import importlib
import pkgutil
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

from dishctl._base import identity_dump
from dishctl.config import CONFIG_SCHEMA_VERSION, RunConfig
from dishctl.errors import ArtifactError, UpToDateError
from dishctl.store import Artifact, ArtifactKey, ArtifactStore, StageWriter, register_make_command

ProgressFn = Callable[..., None]
Opts = dict[str, Any]
TB_DIR = "tb"  # TensorBoard events inside an artifact, beside its CSV log


def no_progress(done: float, total: float | None, description: str = "", **info: Any) -> None:
    """The progress callback of a caller that shows none: `progress(done, total, description, **info)`."""
    return None


def note(progress: Any, text: str) -> None:
    """One line for the user now, through the progress callback's `note` if it has one (the CLI's
    adapter prints it above its bars)."""
    fn = getattr(progress, "note", None)
    if callable(fn):
        fn(text)


@contextmanager
def tensorboard_scalars(w: StageWriter, progress: Any, step_key: str, groups: list[tuple[str, tuple[str, ...]]],
                        **kw: Any) -> Iterator[Callable[[dict[str, Any]], None] | None]:
    """The row callback writing TensorBoard scalars into <artifact>/tb (None without the optional
    extra), announced through `note` as the run starts; closed (flushed) before the artifact is hashed."""
    from dishctl.tblog import open_scalar_log

    log, line = open_scalar_log(w.dir / TB_DIR, step_key, groups, watch=w.store.root / w.key.run, **kw)
    note(progress, line)
    try:
        yield log
    finally:
        if log is not None:
            log.close()


@dataclass(frozen=True)
class Need:
    """One declared input of a stage: the artifact `ref` (key or id) made by stage `stage`.

    optional: a missing artifact is passed to the stage as None instead of stopping it.
    remedy: appended to the error when a required artifact is missing (how to do without it).
    """

    role: str
    ref: ArtifactKey | str
    stage: str
    optional: bool = False
    remedy: str = ""

    @property
    def id(self) -> str:
        return self.ref.id if isinstance(self.ref, ArtifactKey) else str(self.ref).strip("/")


@dataclass(frozen=True)
class Option:
    """A stage-specific CLI option, passed to the stage as `opts[param]`."""

    param: str
    flag: str
    default: Any = None
    help: str = ""
    type: Any = str
    secondary: str | None = None  # '--no-resume' for a boolean '--resume'


@dataclass
class Ctx:
    """What the runner hands a stage: the typed run config, the store, the iteration, the stage's
    options, its seed and torch device (`stage_resources`), and its resolved inputs by role."""

    stage: "Stage"
    cfg: RunConfig
    store: ArtifactStore
    iteration: int
    opts: Opts
    seed: int
    device: str
    force: bool = False
    progress: ProgressFn = no_progress
    needs: list[Need] = field(default_factory=list)
    found: dict[str, Artifact | None] = field(default_factory=dict)
    state: dict[str, Any] = field(default_factory=dict)  # what prepare hands the body
    previous: Artifact | None = None  # an up-to-date artifact the body extends (imitate: more samples)

    def input(self, role: str) -> Artifact:
        art = self.found.get(role)
        if art is None:
            raise ArtifactError(f"stage {self.stage.name}: input {role!r} is not resolved")
        return art


@dataclass
class Prepared:
    """A stage's identity: the config slice its artifact is made from and its inputs (manifest
    order). Both decide 'up to date'; everything that can be wrong with them fails before the body."""

    config: dict[str, Any]
    inputs: list[Artifact]


@dataclass
class StageResult:
    """What a stage returns: the artifact, whether it was already up to date, why it ran."""

    artifact: Artifact
    up_to_date: bool = False
    summary: dict[str, Any] = field(default_factory=dict)
    why: str | None = None  # why it ran: 'new', or which config keys / inputs changed


def _default_prepare(ctx: Ctx) -> Prepared:
    name = ctx.stage.section
    config = {name: identity_dump(getattr(ctx.cfg, name))} if name else {}
    return Prepared(config, [a for a in ctx.found.values() if a is not None])


def every_iteration(cfg: RunConfig, L: int) -> list[tuple[int, Opts]]:
    """The default pipeline plan of a stage: once per iteration 1..L, no options."""
    return [(l, {}) for l in range(1, L + 1)]


@dataclass(frozen=True)
class Stage:
    """A declared stage (see the module docstring).

    name: the CLI command and the artifact's stage name ('fit-latent').
    section: the `RunConfig` section it reads ('fit_latent'), or None.
    key: (cfg, iteration, opts) -> the artifact it writes.
    inputs: (cfg, iteration, opts) -> the artifacts it reads, iteration l-1's included.
    prepare: Ctx -> `Prepared`; default: {section: <section dump>} and the found inputs.
    body: (Ctx, writer) -> summary lines; writes the payload into `writer.dir`.
    finished: (Ctx, artifact) -> whether an up-to-date artifact is complete (default: yes); one
        that is not is handed to the body as `ctx.previous` to extend (imitate asked for more samples).
    replace_reason: (Ctx, artifact) -> why such an unfinished artifact is replaced (the writer's
        `replace_because`: a frozen run still refuses it without --force).
    reused: (Ctx, artifact) -> summary lines of a reused artifact.
    seed_name: (opts) -> the name its seed is derived from (`RunConfig.stage_seed`); None: `cfg.seed`.
    pipeline: (cfg, L) -> [(iteration, opts)] it runs as in `dishctl pipeline`; None: never.
    label: (opts) -> words after the name in the pipeline's step label ('dish' of 'fit-latent dish').
    variant_option: (flag, default) of the option that names the artifact's variant, for the command
        that makes it (store.make_command: a missing input's remedy, the report's lineage).
    """

    name: str
    summary: str
    key: Callable[[RunConfig, int, Opts], ArtifactKey]
    body: Callable[[Ctx, StageWriter], list[Any]]
    section: str | None = None
    inputs: Callable[[RunConfig, int, Opts], list[Need]] = lambda cfg, l, o: []
    prepare: Callable[[Ctx], Prepared] = _default_prepare
    finished: Callable[[Ctx, Artifact], bool] = lambda ctx, art: True
    replace_reason: Callable[[Ctx, Artifact], str] = lambda ctx, art: "it is extended"
    reused: Callable[[Ctx, Artifact], list[Any]] = lambda ctx, art: []
    options: tuple[Option, ...] = ()
    seed_name: Callable[[Opts], str] | None = None
    pipeline: Callable[[RunConfig, int], list[tuple[int, Opts]]] | None = every_iteration
    label: Callable[[Opts], str] = lambda opts: " ".join(str(v) for v in opts.values() if v is not None)
    variant_option: tuple[str, str] | None = None  # (flag, default) naming the artifact's variant: ('--model', 'dish')
    module: str = ""  # the module that declared it (set by `all_stages`)

    def __post_init__(self) -> None:
        flag = f" {self.variant_option[0]} {{variant}}" if self.variant_option else ""
        register_make_command(self.name, f"dishctl {self.name} --run {{run}} --iter {{it}}{flag}",
                              self.variant_option[1] if self.variant_option else "")

    def opts(self, given: Opts) -> Opts:
        """The stage's options: its declared defaults of None overlaid with what was given."""
        out: Opts = {o.param: None for o in self.options}
        unknown = set(given) - set(out)
        if unknown:
            raise TypeError(f"stage {self.name}: unknown options {sorted(unknown)}")
        out.update(given)
        return out


def stage_resources(cfg: RunConfig, seed_name: str | None, iteration: int) -> tuple[int, str]:
    """(seed, torch device) of a stage: a seed derived from the run's one seed per (stage, iteration)
    (the run's seed itself when `seed_name` is None), and the run's resolved device."""
    seed = cfg.seed if seed_name is None else cfg.stage_seed(seed_name, iteration)
    return seed, cfg.torch_device()


def resolve(store: ArtifactStore, need: Need) -> Artifact | None:
    """The artifact a `Need` names, its files verified; None for a missing optional one."""
    if need.optional:
        key = need.ref if isinstance(need.ref, ArtifactKey) else None
        art = store.find(key) if key is not None else (store.get(need.ref, stage=need.stage)
                                                       if (store.root / need.id / "manifest.json").is_file() else None)
        return store.check(art) if art is not None else None
    try:
        return store.get(need.ref, stage=need.stage)
    except ArtifactError as exc:
        if need.remedy:
            raise ArtifactError(f"{exc}; {need.remedy}") from None
        raise


def make_ctx(stage: Stage, cfg: RunConfig, store: ArtifactStore, iteration: int, opts: Opts, *,
             force: bool = False, progress: ProgressFn = no_progress) -> Ctx:
    # every declaration registers the command that makes its artifacts with the store, so that a
    # missing input's error names it whichever stage modules were imported before
    all_stages()
    opts = stage.opts(opts)
    cfg = cfg.at_iteration(iteration)
    seed, device = stage_resources(cfg, stage.seed_name(opts) if stage.seed_name else None, iteration)
    return Ctx(stage, cfg, store, iteration, opts, seed, device, force=force, progress=progress,
               needs=stage.inputs(cfg, iteration, opts))


def prepare(ctx: Ctx) -> Prepared:
    """Resolve the declared inputs and let the stage build its identity (nothing is simulated)."""
    ctx.found = {n.role: resolve(ctx.store, n) for n in ctx.needs}
    prep = ctx.stage.prepare(ctx)
    prep.config = {"config_schema": CONFIG_SCHEMA_VERSION, **prep.config}
    return prep


def status(ctx: Ctx, prep: Prepared) -> tuple[Artifact | None, str | None]:
    """(the up-to-date artifact or None, why it would run: 'new' or the stale reason)."""
    key = ctx.stage.key(ctx.cfg, ctx.iteration, ctx.opts)
    try:
        old = ctx.store.find(key)
    except ArtifactError as exc:
        return None, f"its manifest is unreadable ({exc})"
    if old is None:
        return None, "new"
    why = ctx.store.stale_reason(old, prep.config, prep.inputs)
    return (old, None) if why is None else (None, why)


def run_stage(stage: Stage, cfg: RunConfig, store: ArtifactStore, *, iteration: int = 1, force: bool = False,
              progress: ProgressFn = no_progress, **opts: Any) -> StageResult:
    """Run one declared stage: inputs -> identity -> reuse check -> writer -> body -> result."""
    ctx = make_ctx(stage, cfg, store, iteration, opts, force=force, progress=progress)
    prep = prepare(ctx)
    done, why = status(ctx, prep)
    replace_because = None
    if done is not None and not stage.finished(ctx, done):
        # up to date but asked for more: extended from it (with --force too: force only allows the
        # replacement), which a frozen run refuses without --force
        ctx.previous = done
        why = replace_because = stage.replace_reason(ctx, done)
    elif done is not None:
        if not force:
            return StageResult(done, up_to_date=True, summary={"lines": stage.reused(ctx, done)})
        why = "--force"
    key = stage.key(cfg, iteration, ctx.opts)
    try:
        with store.writer(key, prep.config, prep.inputs, seed=ctx.seed, force=force, replace_because=replace_because) as w:
            lines = stage.body(ctx, w)
    except UpToDateError:
        # another writer finished this very artifact while this one waited for the lock: reuse it
        done, _ = status(ctx, prep)
        if done is None or not stage.finished(ctx, done):
            raise
        return StageResult(done, up_to_date=True, summary={"lines": stage.reused(ctx, done)})
    assert w.artifact is not None
    return StageResult(w.artifact, summary={"lines": lines}, why=why)


# ---------------------------------------------------------------------- the declared stages

_EXTRA: dict[str, Stage] = {}


def register(stage: Stage) -> Stage:
    """Declare a stage from outside the `stages` package (a plug-in, a test)."""
    _EXTRA[stage.name] = stage
    return stage


def all_stages() -> dict[str, Stage]:
    """Every declared stage by name: each `stages/<module>.py` with a `STAGE`, then registered ones."""
    import stages

    out: dict[str, Stage] = {}
    for info in sorted(pkgutil.iter_modules(stages.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"stages.{info.name}")
        st = getattr(mod, "STAGE", None)
        if isinstance(st, Stage):
            out[st.name] = st
    return {**out, **_EXTRA}


def env_identity(cfg: RunConfig) -> dict[str, Any]:
    """The env config as it enters an artifact's config hash: the whole resolved section."""
    return identity_dump(cfg.env)
