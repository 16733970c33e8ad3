"""The run's artifacts as the report reads them: `Report` holds the finished artifacts of one run,
the ones a section used (for the lineage) and the figures to copy; `made_by` and `stale_inputs`
say how an artifact was made and whether its inputs are still the current ones."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from dishctl.errors import ArtifactError
from dishctl.store import Artifact, ArtifactStore, make_command


class Report:
    """Collects the run's artifacts; the sections (`dishctl.report.render`) read them through it."""

    def __init__(self, store: ArtifactStore, run: str, link_in_place: bool = False):
        self.store, self.run, self.link_in_place = store, run, link_in_place
        self.arts: dict[str, Artifact] = {}
        for e in store.entries():
            if e.id.startswith(run + "/") and e.status == "complete" and e.artifact is not None:
                self.arts[e.id] = e.artifact
        if not self.arts:
            known = sorted({e.id.split("/")[0] for e in store.entries()})
            raise ArtifactError(f"run {run!r} has no finished artifacts under {store.root} "
                                f"(runs there: {', '.join(known) or 'none'})")
        self.used: dict[str, Artifact] = {}
        self.figs: list[tuple[Path, str]] = []  # (source, name under fig/)

    def of_stage(self, stage: str) -> list[Artifact]:
        arts = [a for a in self.arts.values() if a.stage == stage]
        return sorted(arts, key=lambda a: (a.manifest.get("iteration", 0), a.id))

    def use(self, art: Artifact) -> str:
        self.used[art.id] = art
        return f"`{art.id}`"

    def fig(self, art: Artifact, name: str, alt: str) -> str | None:
        """A figure of an artifact: linked in place when the report lies inside the run (no copies
        in git), else copied under fig/."""
        if name not in art.manifest.get("files", {}) or not (art.path / name).is_file():
            return None
        self.use(art)
        if self.link_in_place:
            return f"![{alt}](../{art.id.split('/', 1)[1]}/{name})"
        dest = art.id.split("/", 1)[1].replace("/", "_") + "_" + name
        self.figs.append((art.path / name, dest))
        return f"![{alt}](fig/{dest})"

    def stale_inputs(self, art: Artifact) -> list[str]:
        """Inputs whose current artifact differs from the version this one was made from. An input with the
        artifact's own id is the earlier version it continued (a fit warm-started from itself): it was
        replaced by this one, not left behind, so it is not stale."""
        out = []
        for inp in art.manifest.get("inputs", []):
            if inp["id"] == art.id:
                continue
            cur = self.arts.get(inp["id"]) or self._other_run(inp["id"])
            if cur is None:
                out.append(f"{inp['id']} (no longer present)")
            elif cur.digest != inp["digest"]:
                out.append(f"{inp['id']} (made from {inp['digest'][:12]}, now {cur.digest[:12]})")
        return out

    def _other_run(self, aid: str) -> Artifact | None:
        """An input from another run (a warm start such as `fresh-nd1/...`), if it is still there."""
        try:
            return self.store.get(aid, check=False)
        except ArtifactError:
            return None


def made_by(art: Artifact) -> tuple[str, bool]:
    """The command that made an artifact: the one recorded in its manifest, or (older artifacts) the
    stage's command reconstructed from its id (the command its stage registered with the store),
    flagged as such."""
    cmd = art.manifest.get("command")
    if cmd:
        return cmd, True
    card = art.path / "MODEL_CARD.md"  # an exported reference records how it was made in its card
    if card.is_file():
        for line in card.read_text(errors="replace").splitlines():
            if line.startswith("- made by:"):
                return line[len("- made by:"):].strip(), True
    m = art.manifest
    variant = m.get("variant") or ""
    cmd = make_command(m.get("stage", ""), str(m.get("run")), m.get("iteration"), variant)
    return (cmd, False) if cmd else ("?", False)


def read_csv(art: Artifact, name: str) -> list[dict[str, str]]:
    try:
        with open(art.file(name), newline="") as f:
            return list(csv.DictReader(f))
    except ArtifactError:
        return []


def read_json(art: Artifact, name: str) -> dict[str, Any]:
    try:
        return json.loads(art.file(name).read_text())
    except ArtifactError:
        return {}
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"artifact {art.id}: {name} is not valid JSON ({exc})") from None
