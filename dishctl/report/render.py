"""report.md from its sections, and writing it (with its copied figures) atomically."""

from __future__ import annotations

import os
import shutil
import tempfile
from datetime import datetime, timezone
from pathlib import Path

from dishctl import __version__
from dishctl.errors import ConfigError
from dishctl.report.collect import Report
from dishctl.report.comparison import comp_section
from dishctl.report.lineage import lineage_section
from dishctl.report.navigation import navigation_section
from dishctl.report.training import models_section, policy_section
from dishctl.store import ArtifactStore, git_commit

REPORT_DIR = "report"


def render(rep: Report) -> str:
    """The report's markdown: the header, sections 1-4 (which mark the artifacts they read), then the lineage."""
    now = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    commit = git_commit()
    body = [f"# dishctl report: run `{rep.run}`", "",
            f"Generated {now} by `dishctl report --run {rep.run}` (dishctl {__version__}, git "
            f"{(commit or '?')[:10]}) from {len(rep.arts)} finished artifacts under `{rep.store.root}`. "
            "Nothing here is computed anew: each figure is read from the artifact named beside it; "
            "section 5 gives each artifact's digest, the command that made it and whether its inputs "
            "are still the current ones.", ""]
    for section in (policy_section, models_section, comp_section, navigation_section):
        body += section(rep)
    body += lineage_section(rep)
    return "\n".join(body)


def write_report(store: ArtifactStore, run: str, out: Path | None = None) -> Path:
    """Render the run's report into `out` (default <root>/<run>/report/), replacing it atomically."""
    default = store.root / run / REPORT_DIR
    dest = Path(out) if out is not None else default
    rep = Report(store, run, link_in_place=dest.resolve() == default.resolve())
    text = render(rep)
    if dest.exists() and not dest.is_dir():
        raise ConfigError(f"--out {dest}: exists and is not a folder")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".report-", dir=dest.parent))
    try:
        if rep.figs:
            (tmp / "fig").mkdir()
        for src, name in rep.figs:
            shutil.copyfile(src, tmp / "fig" / name)
        (tmp / "report.md").write_text(text)
        _replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest / "report.md"


def _replace(tmp: Path, dest: Path) -> None:
    """Put the folder `tmp` in place of `dest`, the old one removed only once the new one is there."""
    old = None
    if dest.exists():
        old = dest.parent / f".report-old-{os.getpid()}"
        os.replace(dest, old)
    os.replace(tmp, dest)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
