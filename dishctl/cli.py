"""The `dishctl` command line: parse, load the config, call the stage, print a rich summary.

Every user mistake (a `DishError`) becomes one red line and a non-zero exit, never a traceback.
"""

from __future__ import annotations

import inspect
import json
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence

import typer
import typer.core
from rich import box
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from dishctl.cli_common import STATE as _STATE
from dishctl.cli_common import err, out
from dishctl.cli_common import guard as _guard


class _OneLineUsageErrors(typer.core.TyperGroup):
    """Typer's usage errors (`--iter abc`, an unknown option) as the project's one red line and exit
    code 2, like every other mistake, instead of typer's boxed usage panel."""

    def main(self, args: Optional[Sequence[str]] = None, prog_name: Optional[str] = None,
             complete_var: Optional[str] = None, standalone_mode: bool = True, windows_expand_args: bool = True,
             **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode, windows_expand_args, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        except typer.TyperException as exc:  # click's UsageError, BadParameter, NoSuchOption, ...
            if type(exc).__name__ != "NoArgsIsHelpError":  # that one has printed the help, which is the answer
                ctx = getattr(exc, "ctx", None)
                hint = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
                err.print(f"[bold red]error:[/] {escape(exc.format_message())}{escape(hint)}", highlight=False,
                          soft_wrap=True)
            sys.exit(exc.exit_code)
        except typer.Abort:
            err.print("[yellow]aborted[/]")
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(
    cls=_OneLineUsageErrors,
    add_completion=False,
    no_args_is_help=True,
    help="DISH (Ha, Park et al., ICRA 2021) as staged, reproducible CLI invocations. "
    "Stages: imitate -> collect-rollouts -> fit-latent -> evaluate / navigate; `pipeline` runs the L-iteration loop.",
)
artifacts_app = typer.Typer(no_args_is_help=True, help="List, inspect and verify artifacts.")
app.add_typer(artifacts_app, name="artifacts")
from dishctl.cli_maps import maps_app  # noqa: E402  (`dishctl maps generate`)

app.add_typer(maps_app, name="maps")

REPO_ROOT = Path(__file__).resolve().parent.parent


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v",
                                       help="Show pybullet's own output and full tracebacks of internal errors.")) -> None:
    _STATE["verbose"] = verbose
    if verbose:  # the library and worker processes read it (dishctl.quiet)
        from dishctl.quiet import VERBOSE_ENV

        os.environ[VERBOSE_ENV] = "1"

# Options shared by every stage command.
ConfigOpt = typer.Option(None, "--config", "-c", help="YAML config (default configs/humanoid.yaml).")
RunOpt = typer.Option(None, "--run", help="Run name: artifacts go to <artifact_root>/<run>/iter-<l>/<stage>.")
IterOpt = typer.Option(1, "--iter", help="DISH iteration l, 1 to 10 (1 = no internal model yet).")
SeedOpt = typer.Option(None, "--seed", help="Override the config's seed.")
SetOpt = typer.Option(None, "--set", help="Override any config field: --set ppo.batch_size=1024 (repeatable).")
ForceOpt = typer.Option(False, "--force", help="Redo a finished artifact; needed to replace one of a frozen run (the old one is kept until `artifacts gc`).")
DeviceOpt = typer.Option(None, "--device", help="Torch device for learning: cpu, cuda or auto.")
RootOpt = typer.Option(None, "--artifacts", help="Artifact root (default from config, 'artifacts').")


@contextmanager
def captured_c_output() -> Iterator[None]:
    """Keep pybullet's C-level printing (build banner, `b3Warning ... urdfdom` lines, also from
    spawned workers, which inherit the descriptors) off the terminal while a stage runs; rich tables
    and progress bars still get through (`dishctl.quiet.quiet_c_output`). `--verbose` leaves all as is."""
    from dishctl.quiet import quiet_c_output

    with quiet_c_output(enabled=not _STATE["verbose"]):
        yield


def _preflight(cfg: Any, video: Optional[Path] = None) -> None:
    """Checks that need no simulation, so a bad flag fails in a second, not after minutes of work."""
    from dishctl.errors import ConfigError, NotBuiltError

    if cfg.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"--device cuda: this torch build ({torch.__version__}) sees no CUDA device; "
                              "use --device cpu (or auto)")
    if video is not None:
        if Path(video).suffix.lower() not in ("", ".mp4"):
            raise ConfigError(f"--video {video}: expected an .mp4 path")
        try:
            import imageio.v2  # noqa: F401
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise NotBuiltError(f"--video {video}: writing mp4 needs the optional packages imageio and "
                                "imageio-ffmpeg (pip install imageio imageio-ffmpeg); nothing was simulated") from None


def default_config_path() -> Path:
    here = Path("configs/humanoid.yaml")
    return here if here.is_file() else REPO_ROOT / "configs" / "humanoid.yaml"


def load_run_config(config: Optional[Path], run: Optional[str], seed: Optional[int],
                    sets: Optional[list[str]], device: Optional[str] = None, root: Optional[Path] = None):
    from dishctl.config import load_run_config as _load

    overrides = list(sets or [])
    for s in overrides:  # the flags own these: a --set beside them would silently lose to one of them
        key = s.split("=", 1)[0].strip()
        if key in ("run", "artifact_root"):
            from dishctl.errors import ConfigError

            flag = "--run" if key == "run" else "--artifacts"
            raise ConfigError(f"--set {s}: set {key} with {flag} {s.split('=', 1)[1].strip() if '=' in s else '...'}")
    if run is not None:
        overrides.append(f"run={run}")
    if seed is not None:
        overrides.append(f"seed={seed}")
    if device is not None:
        overrides.append(f"device={device}")
    if root is not None:
        overrides.append(f"artifact_root={root}")
    return _load(config if config is not None else default_config_path(), overrides)


def _store(cfg_or_root: Any):
    from dishctl.store import ArtifactStore

    root = Path(getattr(cfg_or_root, "artifact_root", cfg_or_root))
    return ArtifactStore(root, lock_wait_s=float(os.environ.get("DISHCTL_LOCK_WAIT_S", "0") or 0))


def _store_at(root: Optional[Path], config: Optional[Path]):
    """The store at --artifacts, or at the config's artifact_root (which must exist: listing or
    verifying a mistyped root would otherwise report an empty store and exit 0)."""
    store = _store(root if root is not None else _root_from_config(config))
    if not store.root.is_dir():
        from dishctl.errors import ArtifactError

        raise ArtifactError(f"artifact root {store.root}: no such folder (--artifacts, or the config's artifact_root)")
    return store


class RichProgress:
    """Adapter from the library's `progress(done, total, description, **info)` to a rich bar."""

    def __init__(self) -> None:
        self.bar = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
            console=err, transient=False,
            # not a terminal (a log file, `| tee`): rich cannot redraw, and would print every bar
            # once at the very end, after the results; the summaries say it all there
            disable=not err.is_terminal,
        )
        self.tasks: dict[str, Any] = {}

    def __enter__(self) -> "RichProgress":
        return self  # the bar starts with its first task: a stage that is up to date prints no empty bar

    def __exit__(self, *a: Any) -> None:
        if self.tasks:
            self.bar.__exit__(*a)

    def note(self, text: str) -> None:
        """One line above the bars (a stage saying where its live logs go)."""
        (self.bar.console if self.tasks else err).print(text, markup=False, highlight=False, soft_wrap=True)

    def __call__(self, done: float, total: float | None, description: str = "", **info: Any) -> None:
        desc = description or "working"
        text = "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in info.items())
        if desc not in self.tasks:
            if not self.tasks:
                self.bar.__enter__()
            self.tasks[desc] = self.bar.add_task(desc, total=total, info=text)
        self.bar.update(self.tasks[desc], completed=done, total=total, info=text)


def _print_result(command: str, res: Any) -> None:
    art = res.artifact
    if res.up_to_date:
        out.print(f"[green]up to date[/]: {art.id} (config and inputs unchanged; --force to rerun)")
    else:
        out.print(f"[green]done[/]: {art.id}")
        if res.why and res.why != "new":
            out.print(f"[yellow]reran[/] because {res.why}", highlight=False, soft_wrap=True)
    metrics = art.metrics
    if metrics:
        t = Table(title=f"{command} metrics", show_header=True)
        t.add_column("metric")
        t.add_column("value", justify="right")
        for k, v in _flatten(metrics).items():
            t.add_row(k, f"{v:.6g}" if isinstance(v, float) else str(v))
        out.print(t)
    for line in res.summary.get("lines", []):
        out.print(line)


def _flatten(d: dict[str, Any], prefix: str = "", limit: int = 60) -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            flat.update(_flatten(v, key + "."))
        elif isinstance(v, list) and len(v) > 8:
            flat[key] = f"[{len(v)} values]"
        else:
            flat[key] = v
        if len(flat) >= limit:
            break
    return flat


def _run_stage(stage: Any, config: Optional[Path], run: Optional[str], iteration: int, seed: Optional[int],
               sets: Optional[list[str]], force: bool, device: Optional[str], root: Optional[Path],
               opts: dict[str, Any]) -> Any:
    def go() -> Any:
        from dishctl.config import check_iteration
        from stages._common import run_stage

        check_iteration(iteration)
        cfg = load_run_config(config, run, seed, sets, device, root)
        _preflight(cfg, opts.get("video"))
        store = _store(cfg)
        with captured_c_output():
            with RichProgress() as progress:
                res = run_stage(stage, cfg, store, iteration=iteration, force=force, progress=progress, **opts)
        _print_result(stage.name, res)
        return res

    return _guard(go)


# Options every declared stage takes, as (parameter, annotation, typer option).
_COMMON = (
    ("config", Optional[Path], ConfigOpt), ("run", Optional[str], RunOpt), ("iteration", int, IterOpt),
    ("seed", Optional[int], SeedOpt), ("sets", Optional[list[str]], SetOpt), ("force", bool, ForceOpt),
    ("device", Optional[str], DeviceOpt), ("root", Optional[Path], RootOpt),
)


def stage_command(stage: Any) -> Callable[..., None]:
    """A typer command for a declared stage: the common options plus the stage's own."""
    common = [name for name, _, _ in _COMMON]

    def command(**kw: Any) -> None:
        given = {n: kw.pop(n) for n in common}
        _run_stage(stage, opts=kw, **given)

    params = [inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=opt, annotation=ann) for n, ann, opt in _COMMON]
    for o in stage.options:
        flags = f"{o.flag}/{o.secondary}" if o.secondary else o.flag
        ann = o.type if o.default is not None else Optional[o.type]
        params.append(inspect.Parameter(o.param, inspect.Parameter.KEYWORD_ONLY, annotation=ann,
                                        default=typer.Option(o.default, flags, help=o.help)))
    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__doc__ = stage.summary
    command.__name__ = stage.name.replace("-", "_")
    return command


def add_stage_commands(target: typer.Typer) -> None:
    """One command per declared stage (`stages._common.all_stages`)."""
    from stages._common import all_stages

    for stage in all_stages().values():
        target.command(stage.name)(stage_command(stage))


add_stage_commands(app)


@app.command()
def pipeline(
    config: Optional[Path] = ConfigOpt, run: Optional[str] = RunOpt,
    seed: Optional[int] = SeedOpt, sets: Optional[list[str]] = SetOpt, force: bool = ForceOpt,
    device: Optional[str] = DeviceOpt, root: Optional[Path] = RootOpt,
    iterations: Optional[int] = typer.Option(None, "--iterations", "-L", help="L, 1 to 10 (default from config)."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Only print the plan: each step up to date, or why it would run."),
) -> None:
    """Run the L-iteration DISH loop (Algorithm 2) as the same stage calls, resuming finished stages."""
    def go() -> None:
        from stages import pipeline as pl

        extra = list(sets or []) + ([f"iterations={iterations}"] if iterations is not None else [])
        cfg = load_run_config(config, run, seed, extra, device, root)  # validated: L is capped
        store = _store(cfg)
        if dry_run:
            t = Table(title=f"pipeline plan: run {cfg.run}, L = {cfg.iterations}", box=box.SIMPLE_HEAD)
            from stages._estimate import hms

            t.add_column("step", no_wrap=True)
            t.add_column("status", overflow="fold")
            t.add_column("est.", justify="right", no_wrap=True)
            total, guessed = 0.0, False
            for label, what, est in pl.dry_run(cfg, store):
                if est is not None:
                    total += est.seconds
                    guessed = guessed or not est.measured
                t.add_row(label, what, "" if est is None else hms(est.seconds) + ("" if est.measured else "*"))
            t.add_row("total", "", hms(total))
            out.print(t)
            if guessed:
                out.print("* no finished artifact of that stage in this store has timed itself yet: the rate "
                          "is the reference's 2-core machine's (stages/_estimate.py)")
            return
        _preflight(cfg)

        def announce(step: str, res: Any) -> None:
            _print_result(step, res)

        # one pipeline per run: a second one would interleave with this one stage by stage
        with store.run_lock(cfg.run), captured_c_output():
            with RichProgress() as progress:
                pl.run_pipeline(cfg, store, force=force, progress=progress, on_stage=announce,
                                on_start=lambda s: err.print(f"[bold cyan]>> {s}[/]"))

    _guard(go)


@app.command()
def report(
    config: Optional[Path] = ConfigOpt, run: Optional[str] = RunOpt, root: Optional[Path] = RootOpt,
    out_dir: Optional[Path] = typer.Option(None, "--out", help="Folder for report.md and fig/ (default <artifacts>/<run>/report)."),
) -> None:
    """Write report.md (Tables Comp1/Comp2 beside the paper's, navigation, the policy's yaw by
    command, the models, and every number's lineage) from a run's finished artifacts."""

    def go():
        from dishctl.report import write_report

        store = _store_at(root, config)
        run_name = run or (load_run_config(config, None, None, None).run if config is not None else "reference")
        path = write_report(store, run_name, out_dir)
        out.print(f"report: {path}")

    _guard(go)


@app.command()
def play(
    policy: str = typer.Option("deepmimic:humanoid3d_walk", "--policy", help="deepmimic:<name> or an imitate artifact id."),
    clip: Optional[str] = typer.Option(None, "--clip", help="Clip name or path to imitate (e.g. humanoid3d_walk)."),
    task: Optional[str] = typer.Option(None, "--task", help="left, straight or right (the config's walker clips)."),
    command: Optional[float] = typer.Option(None, "--command", help="Command h (default w^T t)."),
    episodes: int = typer.Option(10, "--episodes", min=1),
    seconds: float = typer.Option(20.0, "--seconds", min=0.1),
    seed: int = typer.Option(0, "--seed"),
    as_json: bool = typer.Option(False, "--json", help="Print per-episode results as JSON."),
    video: Optional[Path] = typer.Option(None, "--video", help="Render the first episode to an mp4."),
    config: Optional[Path] = ConfigOpt, sets: Optional[list[str]] = SetOpt, root: Optional[Path] = RootOpt,
) -> None:
    """Run a policy on the physics humanoid and report survival, imitation reward and distance."""

    def go():
        cfg = load_run_config(config, None, None, sets, None, root)
        _preflight(cfg, video)
        with captured_c_output():
            from stages import play as play_stage

            rows = play_stage.run(cfg, policy=policy, clip=clip, task=task, command=command, episodes=episodes,
                           seconds=seconds, seed=seed, video=video)
        if as_json:
            sys.stdout.write(json.dumps(rows, indent=2) + "\n")
            return
        cols = [("episode", "ep"), ("task", "task"), ("h", "h"), ("phase", "phase0"), ("seconds", "alive s"),
                ("fell", "fell"), ("mean_reward", "reward"), ("distance", "dist m"), ("yaw_rate", "yaw rad/s")]
        cols = [(k, label) for k, label in cols if rows and k in rows[0]]
        t = Table(title=f"play {policy}")
        for _, label in cols:
            t.add_column(label, justify="right", no_wrap=True)
        for r in rows:
            t.add_row(*[f"{r[k]:.3f}" if isinstance(r[k], float) else str(r[k]) for k, _ in cols])
        out.print(t)
        if rows:
            alive = sum(not r.get("fell", False) for r in rows)
            mean = lambda k: sum(float(r[k]) for r in rows) / len(rows)  # noqa: E731
            out.print(f"survived {alive}/{len(rows)}; mean seconds {mean('seconds'):.2f}, "
                      f"reward {mean('mean_reward'):.3f}, distance {mean('distance'):.2f} m")

    _guard(go)


@app.command()
def demo(
    config: Optional[Path] = ConfigOpt, root: Optional[Path] = RootOpt,
    video: Optional[bool] = typer.Option(None, "--video/--no-video",
                                         help="Render navigate.mp4 (default: when the video extra, imageio, is installed)."),
) -> None:
    """The shipped reference (artifacts/reference, DISH+) escaping the bug trap: one navigation episode
    under the scratch run 'demo', which reads the reference's policy and model and never writes them."""

    def go() -> None:
        import importlib.util

        from stages import demo as demo_stage

        cfg = load_run_config(config, None, None, None, None, root)
        want = video if video is not None else all(importlib.util.find_spec(m) for m in ("imageio", "imageio_ffmpeg"))
        _preflight(cfg, Path("navigate.mp4") if want else None)
        err.print("[bold cyan]>> demo: the shipped reference escaping the bug trap[/]")
        with captured_c_output():
            with RichProgress() as progress:
                res = demo_stage.run(cfg, _store(cfg), video=want, progress=progress)
        _print_result("navigate", res)
        if not want:
            out.print("video: none (pip install -e '.[video]' for navigate.mp4)", markup=False)

    _guard(go)


@artifacts_app.command("ls")
def artifacts_ls(
    config: Optional[Path] = ConfigOpt, root: Optional[Path] = RootOpt,
    run: Optional[str] = typer.Option(None, "--run", help="Only this run."),
    as_json: bool = typer.Option(False, "--json", help="One JSON list of {id, status, finished, config_hash, metrics}."),
) -> None:
    """List artifacts: complete ones with their key metrics, unfinished ones as 'partial'."""

    def go():
        store = _store_at(root, config)
        rows = []
        for e in store.entries():
            if run and not e.id.startswith(run + "/"):
                continue
            m = e.artifact.manifest if e.artifact is not None else {}
            rows.append({"id": e.id, "status": e.status, "frozen": store.is_frozen(e.id.split("/")[0]),
                         "finished": m.get("finished"), "config_hash": m.get("config_hash"),
                         "metrics": m.get("metrics", {}), **({"problem": e.problem} if e.problem else {})})
        if as_json:
            sys.stdout.write(json.dumps(rows, indent=2, default=str) + "\n")
            return
        frozen = sorted({r["id"].split("/")[0] for r in rows if r["frozen"]})
        title = f"artifacts in {store.root}" + (f" (frozen: {', '.join(frozen)})" if frozen else "")
        t = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False)
        id_w = max([len(r["id"]) for r in rows] + [2])
        # ids are what users copy: never cut; on a narrow terminal the time and hash columns go
        # (`artifacts show` and --json have them) before an id would be shortened
        wide = out.width >= id_w + 8 + 16 + 8 + 12 + 20
        t.add_column("id", no_wrap=True, min_width=id_w)
        t.add_column("status", no_wrap=True)
        if wide:
            t.add_column("finished", no_wrap=True)
            t.add_column("config", no_wrap=True)
        t.add_column("metrics", overflow="fold", ratio=1)
        colour = {"complete": "green", "partial": "yellow", "corrupt": "red"}
        for r in rows:
            status = f"[{colour[r['status']]}]{r['status']}[/]"
            if r["status"] != "complete":
                t.add_row(r["id"], status, *(["", ""] if wide else []), r.get("problem", "") or "")
                continue
            ms = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                           for k, v in list(_flatten(r["metrics"]).items())[:4])
            when = [(r["finished"] or "")[:16].replace("T", " "), (r["config_hash"] or "")[:8]] if wide else []
            t.add_row(r["id"], status, *when, ms)
        out.print(t)

    _guard(go)


@artifacts_app.command("gc")
def artifacts_gc(
    config: Optional[Path] = ConfigOpt, root: Optional[Path] = RootOpt,
    dry_run: bool = typer.Option(False, "--dry-run", help="Only list what would be deleted."),
) -> None:
    """Delete the replaced artifacts kept under <run>/iter-<l>/.replaced/ (nothing else)."""

    def go():
        store = _store_at(root, config)
        gone = store.gc(dry_run=dry_run)
        for p, n in gone:
            out.print(f"{'would delete' if dry_run else 'deleted'}: {p} ({n / 1e6:.1f} MB)", highlight=False)
        total = sum(n for _, n in gone) / 1e6
        out.print(f"{len(gone)} replaced artifacts, {total:.1f} MB{' (dry run)' if dry_run else ' freed'}")

    _guard(go)


@artifacts_app.command("restore")
def artifacts_restore(
    artifact_id: str = typer.Argument(..., help="Artifact id <run>/iter-<l>/<stage>[-variant] to put back."),
    copy: Optional[str] = typer.Option(None, "--copy", help="Folder name of the kept copy under .replaced/ "
                                       "(default: the newest)."),
    config: Optional[Path] = ConfigOpt, root: Optional[Path] = RootOpt,
) -> None:
    """Put a replaced artifact back from <run>/iter-<l>/.replaced/; the one in place is kept there in turn."""

    def go():
        store = _store_at(root, config)
        final, aside = store.restore(artifact_id, copy)
        out.print(f"restored {artifact_id} from the kept copy" + (f"; the one it replaced is kept at {aside}" if aside else ""),
                  highlight=False)
        store.get(artifact_id)  # verified against its manifest: ArtifactError naming the file otherwise

    _guard(go)


@artifacts_app.command("freeze")
def artifacts_freeze(
    run_name: str = typer.Argument(..., help="Run to freeze (its finished artifacts are never replaced without --force)."),
    config: Optional[Path] = ConfigOpt, root: Optional[Path] = RootOpt,
    undo: bool = typer.Option(False, "--undo", help="Unfreeze instead."),
) -> None:
    """Mark a run frozen (a FROZEN file in its folder), or unfreeze it with --undo."""

    def go():
        store = _store_at(root, config)
        store.freeze(run_name, not undo)
        out.print(f"run {run_name!r} is {'no longer ' if undo else ''}frozen")

    _guard(go)


@artifacts_app.command("show")
def artifacts_show(
    artifact_id: str = typer.Argument(..., help="Artifact id <run>/iter-<l>/<stage>[-variant]."),
    config: Optional[Path] = ConfigOpt, root: Optional[Path] = RootOpt,
) -> None:
    """Show an artifact's manifest (inputs, files, provenance) and metrics as tables."""
    def go():
        store = _store_at(root, config)
        art = store.get(artifact_id, check=False)  # showing a damaged artifact is how one inspects it
        m = art.manifest
        t = Table(title=f"artifact {art.id}", show_header=False)
        for k in ("stage", "variant", "iteration", "seed", "config_hash", "dishctl_version", "git_commit", "started", "finished"):
            t.add_row(k, str(m.get(k)))
        for inp in m.get("inputs", []):
            t.add_row("input", f"{inp['id']} ({inp['digest'][:12]})")
        out.print(t)
        f = Table(title="files")
        f.add_column("file")
        f.add_column("bytes", justify="right")
        f.add_column("sha256")
        for name, meta in m.get("files", {}).items():
            f.add_row(name, str(meta["bytes"]), meta["sha256"][:16])
        out.print(f)
        if m.get("metrics"):
            mt = Table(title="metrics")
            mt.add_column("metric")
            mt.add_column("value", justify="right")
            for k, v in _flatten(m["metrics"], limit=400).items():
                mt.add_row(k, f"{v:.6g}" if isinstance(v, float) else str(v))
            out.print(mt)

    _guard(go)


@artifacts_app.command("verify")
def artifacts_verify(
    artifact_id: Optional[str] = typer.Argument(None, help="One artifact id (default: all)."),
    config: Optional[Path] = ConfigOpt, root: Optional[Path] = RootOpt,
) -> None:
    """Re-hash every payload file and report corruption; exits 1 if anything is wrong."""
    def go():
        store = _store_at(root, config)
        bad = 0
        results = store.verify(artifact_id)
        for aid, problems in results:
            if problems:
                bad += 1
                for p in problems:
                    err.print(f"[bold red]corrupt[/]: {escape(f'{aid}: {p}')}", highlight=False, soft_wrap=True)
            else:
                out.print(f"[green]ok[/]: {aid}")
        out.print(f"{len(results)} artifacts checked, {bad} corrupt")
        if bad:
            raise typer.Exit(code=1)

    _guard(go)


@artifacts_app.command("export")
def artifacts_export(
    run_name: str = typer.Argument(..., help="Run whose finished artifacts to export."),
    output: Path = typer.Option(..., "--output", "-o", help="Archive to write (.tar, or .tar.gz / .tgz compressed)."),
    config: Optional[Path] = ConfigOpt, root: Optional[Path] = RootOpt,
) -> None:
    """Write a run's finished artifacts with their manifests to one tar archive (verified first)."""

    def go():
        from dishctl.transfer import export_run

        res = export_run(_store_at(root, config), run_name, output)
        out.print(f"exported run {res.run!r}: {len(res.artifacts)} artifacts, {res.bytes / 1e6:.1f} MB of payload "
                  f"-> {res.archive}", highlight=False, soft_wrap=True)
        if res.outside_inputs:
            out.print(f"[yellow]note[/]: inputs from other runs are not in the archive: {', '.join(res.outside_inputs)}",
                      highlight=False, soft_wrap=True)

    _guard(go)


@artifacts_app.command("import")
def artifacts_import(
    archive: Path = typer.Argument(..., help="Archive made by `dishctl artifacts export`."),
    config: Optional[Path] = ConfigOpt, root: Optional[Path] = RootOpt,
) -> None:
    """Put an exported run into the artifact root, every manifest and file verified by sha256 first
    (a tampered or truncated archive writes nothing)."""

    def go():
        from dishctl.transfer import import_archive

        res = import_archive(_store(root if root is not None else _root_from_config(config)), archive)
        present = f" ({len(res.present)} already present, unchanged)" if res.present else ""
        out.print(f"imported run {res.run!r} from {res.archive}: {len(res.artifacts)} artifacts{present}, "
                  f"{res.bytes / 1e6:.1f} MB verified", highlight=False, soft_wrap=True)
        if res.outside_inputs:
            out.print(f"[yellow]note[/]: inputs from other runs, not in the archive: {', '.join(res.outside_inputs)}",
                      highlight=False, soft_wrap=True)

    _guard(go)


def _root_from_config(config: Optional[Path]) -> Path:
    if config is None:
        return Path("artifacts")
    return Path(load_run_config(config, None, None, None).artifact_root)


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":  # pragma: no cover
    app()
