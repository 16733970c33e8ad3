"""`dishctl report`: the paper's tables and tasks for one run, read from its artifacts.

The report computes nothing new: every number is read from a finished artifact of the run (its
manifest metrics or a payload file), and section "Lineage" names, for every artifact used, its id,
digest, the git commit and command that made it, and its inputs, and says when an artifact was made
from an older version of one of its inputs (stale). Figures are copied next to `report.md`.

Sections: the low-level policy per iteration (samples, throughput, the in-training evaluation's yaw
rate and speed by command), the internal models per iteration (epochs, held-out reconstruction,
open-loop root error, ELBO), Table Comp1 and Comp2 (ours, mean +- std and episode counts, beside the
paper's values), and navigation (success, time to goal, collisions, falls per map, planner, model).

Output: <root>/<run>/report/report.md, replaced atomically; its figures link to the artifacts'
own PNGs in the run (nothing copied), or, with another `--out` folder, are copied under fig/.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import tempfile
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

from dishctl import __version__
from dishctl.errors import ArtifactError, ConfigError
from dishctl.latent.config import PAPER_R
from dishctl.planning.evaluate import METRICS, PAPER_COMP1, PAPER_COMP2, TRUE_PATH_METRICS
from dishctl.registry import DISH, MODELS
from dishctl.registry import TASKS as TASK_NAMES
from dishctl.store import Artifact, ArtifactStore, git_commit, make_command

TASKS = tuple(TASK_NAMES.names())
# The clips' own yaw rates (deg/s, left turn positive), measured from the reference motion.
CLIP_YAW_DPS = {"left": 45.0, "straight": 0.0, "right": -43.0}
MODEL_NAMES = {e.name: e.facts["display"] for e in MODELS}
REPORT_DIR = "report"


def _elbo_r4(a: Any) -> Any:
    """A DISH fit's held-out ELBO at R = 4: its own held-out ELBO when it was fitted at R = 4 (the
    default), `held_elbo_r4` when fitted at fewer passes; None for the baselines and where unknown."""
    m = a.metrics
    if "held_elbo_r4" in m:
        return m["held_elbo_r4"]
    R = a.manifest.get("config", {}).get("fit_latent", {}).get("apiae", {}).get("R", PAPER_R)
    return m.get("held_elbo") if R == PAPER_R else None


def _f(v: Any, nd: int = 3) -> str:
    if v is None or v == "":
        return "–"
    if isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            return v
    if isinstance(v, float) and not math.isfinite(v):
        return "–"
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def _table(header: list[str], rows: Iterable[list[Any]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out


def model_label(model: str, iteration: int) -> str:
    base = MODEL_NAMES.get(model, model)
    if model == DISH:
        return "DISH" if iteration == 1 else ("DISH+" if iteration == 2 else f"DISH (L={iteration})")
    return base if iteration == 1 else f"{base} (L={iteration})"


def made_by(art: Artifact) -> tuple[str, bool]:
    """The command that made an artifact: the one recorded in its manifest, or (older artifacts) the
    stage's command reconstructed from its id, flagged as such."""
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


class Report:
    """Collects the run's artifacts and renders report.md."""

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

    # -- helpers ----------------------------------------------------------------------------------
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

    # -- sections ---------------------------------------------------------------------------------
    def policy(self) -> list[str]:
        lines = ["## 1. The low-level policy pi(a | s, h)", ""]
        arts = self.of_stage("imitate")
        if not arts:
            return lines + ["No `imitate` artifact in this run.", ""]
        rows, figs = [], []
        for a in arts:
            it = a.manifest.get("iteration")
            m = a.metrics
            log = _read_csv(a, "train_log.csv")
            evals = [r for r in log if r.get("eval_yaw_dps_t0") not in (None, "", "nan")]
            last = evals[-5:]
            cells = []
            for t in range(len(TASKS)):
                ys = [float(r[f"eval_yaw_dps_t{t}"]) for r in last]
                vs = [float(r[f"eval_speed_t{t}"]) for r in last if r.get(f"eval_speed_t{t}") not in (None, "")]
                cells.append(f"{_mean_std(ys, 1, signed=True)} ({_f(_mean(vs), 2)} m/s)" if ys else "–")
            sps = [float(r["samples_per_s"]) for r in log[-20:] if r.get("samples_per_s")]
            rps = " / ".join(_f(m.get(f"reward_per_step_t{t}")) for t in range(3))
            secs = last[0].get("eval_seconds_t0") if last else None
            rows.append([self.use(a), it, f"{int(m.get('samples', 0)):,}", _f(m.get("wall_s", 0) / 3600, 2),
                         _f(_mean(sps), 0), rps, *cells, f"{len(last)} x 4 x {_f(secs, 0)} s" if last else "–"])
            g = self.fig(a, "learning_curve.png", f"learning curve, iteration {it}")
            if g:
                figs.append(g)
        lines += _table(["artifact", "L", "samples", "wall [h]", "samples/s (last 20 iters)",
                         "reward/step left / straight / right (last iter)",
                         "yaw [deg/s] h=-1 (left)", "yaw h=0 (straight)", "yaw h=+1 (right)", "evaluations"], rows)
        lines += ["", "Yaw rate by command: the in-training evaluation (train_log.csv `eval_yaw_dps_t*`, "
                  "deterministic actions, random phase), mean +- std over the last evaluations listed. "
                  f"The clips turn at {CLIP_YAW_DPS['left']:+.0f} / 0 / {CLIP_YAW_DPS['right']:+.0f} deg/s "
                  "(turn_left1 / 0walk_forward / turn_right1); a larger sample of episodes is in each "
                  "artifact's MODEL_CARD.md.", ""]
        lines += figs + [""]
        return lines

    def models(self) -> list[str]:
        lines = ["## 2. The internal models", ""]
        arts = self.of_stage("fit-latent")
        if not arts:
            return lines + ["No `fit-latent` artifact in this run.", ""]
        rows, figs = [], []
        for a in arts:
            m, it = a.metrics, a.manifest.get("iteration", 1)  # the store writes it; 1 as elsewhere in the report
            model = str(m.get("model") or a.manifest.get("variant"))  # str: as the table would print it
            rows.append([self.use(a), model_label(model, it), m.get("epochs", "–"), m.get("stopped", "–"),
                         _f(m.get("held_recon_rms")), _f(m.get("root_err_1s")), _f(m.get("root_err_5s")),
                         _f(_elbo_r4(a), 1), _f(m.get("held_elbo_first_pass"), 1),
                         m.get("warm_start", "scratch")])
            for name, alt in (("curve.png", "fit curve"), ("latent.png", "latent space"), ("rollouts.png", "rollouts")):
                g = self.fig(a, name, f"{alt}: {model_label(model, it)}")
                if g:
                    figs.append(g)
        lines += _table(["artifact", "model", "epochs", "stopped by", "held-out recon RMS [of std]",
                         "open-loop root error 1 s [m]", "5 s [m]", "held-out ELBO (R=4)", "ELBO (R=1)",
                         "warm start"], rows)
        lines += ["", "Paper: reconstruction 0.382 (DISH), 0.841 (DISH+), 0.129 (sas'), 0.139 (shs'), 2.335 "
                  "(zaz'). Root error: the planar root path predicted open loop from held-out episodes under "
                  "the recorded commands (sas'/zaz': actions), RMS at 1 s and 5 s.", ""]
        lines += figs + [""]
        return lines

    def comp_tables(self) -> list[str]:
        lines = ["## 3. Trajectory following (Table Comp1 and Comp2)", ""]
        arts = self.of_stage("evaluate")
        if not arts:
            return lines + ["No `evaluate` artifact in this run.", ""]
        c1, c2 = self._comp_rows(arts)
        order = sorted(c1, key=lambda k: (list(MODEL_NAMES).index(k[0]) if k[0] in MODEL_NAMES else 9, k[1]))
        lines += self._comp1_table(c1, order)
        lines += ["", "### Comp2: per task (ours / paper)", ""]
        lines += self._comp2_table(c2, order) + [""]
        lines += self._split_table(c1, c2, order)
        lines += self._segment_table(c1, c2, order)
        return lines + self._path_figures(c1, order) + [""]

    @staticmethod
    def _segment_table(c1: dict[tuple[str, int], tuple[dict, Artifact]], c2: dict[tuple[str, int, str], tuple[dict, Artifact]],
                       order: list[tuple[str, int]]) -> list[str]:
        """plan-ref / plan-true over each plan's executed segment (evaluate artifacts since 2026-12-22)
        beside the whole-horizon figures and the paper's, which do not say which reading they are."""
        if not any("plan_true_seg" in c1[k][0] for k in order):
            return []
        rows = []
        for k in order:
            row = [model_label(*k)]
            for got, paper in [(c1.get(k), PAPER_COMP1.get(k))] + [(c2.get((k[0], k[1], t)), PAPER_COMP2.get((k[0], k[1], t)))
                                                               for t in TASKS]:
                for m in ("plan_ref", "plan_true"):
                    row.append("–" if got is None else f"{_cell(got[0], m)} / {_cell(got[0], m + '_seg')} / {_paper(paper, m)}")
            rows.append(row)
        hdr = ["model"] + [f"{t}: {m}" for t in ("all",) + tuple(TASKS) for m in ("plan-ref", "plan-true")]
        return ["### plan-ref and plan-true: whole plan / executed segment / paper", "",
                "The paper's \"planned trajectory\" can be read two ways: every plan over its whole 5 s horizon "
                "(the tables above), or only the part of each plan that is executed before the next replanning "
                "(the first second at 1 Hz), the plans' segments joined into one trajectory. The paper does not "
                "say which; both are given here, the paper's value last.", ""] + _table(hdr, rows) + [""]

    @staticmethod
    def _split_table(c1: dict[tuple[str, int], tuple[dict, Artifact]], c2: dict[tuple[str, int, str], tuple[dict, Artifact]],
                     order: list[tuple[str, int]]) -> list[str]:
        """ref-true split into its cross-track part (what steering with h corrects) and the walker's
        pace against the clip's (which h does not command); evaluate artifacts since 2026-12-17."""
        if not any("ref_cross" in c1[k][0] for k in order):
            return []
        rows = []
        for k in order:
            row = [model_label(*k)]
            for got in [c1.get(k)] + [c2.get((k[0], k[1], t)) for t in TASKS]:
                row += ["–"] * 3 if got is None else [_cell(got[0], m) for m in ("ref_true", "ref_cross", "speed")]
            rows.append(row)
        hdr = ["model"] + [f"{t}: {m}" for t in ("all",) + tuple(TASKS) for m in ("ref-true", "cross-track", "speed / clip's")]
        return ["### ref-true: cross-track error and pace", "",
                "ref-true is time-indexed: a walker slower than the clip falls behind along the path even when it "
                "steers onto it. Cross-track = RMS distance from the executed root to the reference path (within "
                "+-3 s); speed = executed path length over the reference's over the same time.", ""] + _table(hdr, rows) + [""]

    @staticmethod
    def _comp_rows(arts: list[Artifact]) -> tuple[dict[tuple[str, int], tuple[dict, Artifact]],
                                                  dict[tuple[str, int, str], tuple[dict, Artifact]]]:
        """Comp1 rows by (model, iteration) and Comp2 rows by (model, iteration, task), each from the
        evaluate artifact of the highest iteration that has it (artifacts come in iteration order)."""
        c1: dict[tuple[str, int], tuple[dict, Artifact]] = {}
        c2: dict[tuple[str, int, str], tuple[dict, Artifact]] = {}
        for a in arts:
            it_a = a.manifest.get("iteration", 1)
            metrics = _read_json(a, "metrics.json")  # read once for both tables
            for r in metrics.get("comp1", []):
                c1[(r["model"], int(r.get("iteration", it_a)))] = (r, a)
            for r in metrics.get("comp2", []):
                c2[(r["model"], int(r.get("iteration", it_a)), r["task"])] = (r, a)
        return c1, c2

    def _comp1_table(self, c1: dict[tuple[str, int], tuple[dict, Artifact]], order: list[tuple[str, int]]) -> list[str]:
        rows = []
        for k in order:
            r, a = c1[k]
            cells = [_cell(r, m) for m in METRICS]
            paper = [_paper(PAPER_COMP1.get(k), m) for m in METRICS]
            rows.append([model_label(*k), f"{r['episodes']}", f"{r['falls']}", *cells, *paper, self.use(a)])
        lines = ["Ours: mean +- std over episodes (metres; recon in units of the feature std); F = the "
                 "humanoid fell in some episode of that row (the mean before the fall is in metrics.json). "
                 "Paper: Table Comp1 of Ha, Park et al. (2021).", ""]
        return lines + _table(["model", "episodes", "falls", "recon", "ref-true", "plan-ref", "plan-true",
                               "paper recon", "paper ref-true", "paper plan-ref", "paper plan-true", "artifact"], rows)

    @staticmethod
    def _comp2_table(c2: dict[tuple[str, int, str], tuple[dict, Artifact]], order: list[tuple[str, int]]) -> list[str]:
        rows = []
        for k in order:
            row = [model_label(*k)]
            for task in TASKS:
                got = c2.get((k[0], k[1], task))
                if got is None:
                    row += ["–"] * 3
                    continue
                pp = PAPER_COMP2.get((k[0], k[1], task))
                row += [f"{_cell(got[0], m)} / {_paper(pp, m)}" for m in ("ref_true", "plan_ref", "plan_true")]
            eps = [str(c2[(k[0], k[1], t)][0]["episodes"]) for t in TASKS if (k[0], k[1], t) in c2]
            rows.append(row + ["/".join(eps)])
        hdr = ["model"] + [f"{t}: {m}" for t in TASKS for m in ("ref-true", "plan-ref", "plan-true")] + ["episodes"]
        return _table(hdr, rows)

    def _path_figures(self, c1: dict[tuple[str, int], tuple[dict, Artifact]], order: list[tuple[str, int]]) -> list[str]:
        lines = []
        for k in order:
            files = c1[k][1].manifest.get("files", {})
            for task in TASKS:
                name = next((n for n in (f"paths_{k[0]}_iter{k[1]}_{task}.png", f"paths_{k[0]}_{task}.png")
                             if n in files), None)
                g = self.fig(c1[k][1], name, f"paths {model_label(*k)} {task}") if name else None
                if g:
                    lines.append(g)
        return lines

    def navigation(self) -> list[str]:
        lines = ["## 4. Navigation", ""]
        arts = self.of_stage("navigate")
        if not arts:
            return lines + ["No `navigate` artifact in this run.", ""]
        rows, figs = [], []
        for a in arts:
            m = _read_json(a, "metrics.json")
            s = m.get("summary", {})
            cfg = a.manifest.get("config", {}).get("navigate", {})
            eps = m.get("episodes", [])
            ttg = [e["time_to_goal"] for e in eps if e.get("success") and e.get("time_to_goal") is not None]
            it = a.manifest.get("iteration", 1)
            gd = cfg.get("goal_distance", {})
            gd = gd if isinstance(gd, dict) else {"kind": gd, "route_margin": cfg.get("route_margin", 0.0)}
            goal = (f"geodesic, margin {_f(gd.get('route_margin', 0.0), 2)} m" if gd.get("kind") == "geodesic"
                    else "euclidean (paper)")
            if float(cfg.get("lead_in_s", 0.0) or 0.0) > 0:
                goal += f"; running start {_f(cfg['lead_in_s'], 1)} s"
            rows.append([m.get("map", cfg.get("map")), cfg.get("planner_kind", "?"), model_label(cfg.get("model", "?"), it), goal,
                         f"{s.get('successes', 0)}/{s.get('episodes', len(eps))}", _mean_std(ttg, 1) if ttg else "–",
                         _f(s.get("path_length_mean"), 1), s.get("collisions", "–"), s.get("falls", "–"),
                         _f(s.get("min_clearance"), 2), self.use(a)])
            g = self.fig(a, "navigate.png", f"{m.get('map')} {cfg.get('planner_kind')} {cfg.get('model')}, goal distance {goal}")
            if g:
                figs.append(g)
        lines += _table(["map", "planner", "model", "goal distance", "success", "time to goal [s]", "path [m]", "collisions",
                         "falls", "min clearance [m]", "artifact"], rows)
        lines += ["", "Success = goal reached with no fall (collisions counted separately). Goal distance: the "
                  "reward's -|p_goal - p|^2 (the paper's), or the option `navigate.goal_distance: geodesic` (the squared "
                  "length of the shortest route round the obstacles at the given extra clearance; not the paper's); a running start "
                  "(`navigate.lead_in_s`) walks the humanoid in from behind the start first, over at most that long: where the map leaves "
                  "less room behind the start (the bug trap's closed end), it is shortened to the free length. Paper: the "
                  "bug trap and the cluttered map are solved by DISH (Fig. 'planning'), no rates given.", ""]
        return lines + figs + [""]

    def lineage(self) -> list[str]:
        lines = ["## 5. Lineage", "",
                 "Every artifact a number above was read from. `made by`: the command recorded in the "
                 "manifest; *(reconstructed)* for artifacts made before commands were recorded (their "
                 "exact options are in artifacts/reference/README.md and the manifest's config).", ""]
        rows = []
        for aid in sorted(self.used):
            a = self.used[aid]
            cmd, recorded = made_by(a)
            stale = self.stale_inputs(a)
            inputs = ", ".join(f"{i['id']} ({i['digest'][:12]}{', its own earlier version' if i['id'] == aid else ''})"
                               for i in a.manifest.get("inputs", [])) or "–"
            rows.append([f"`{aid}`", a.digest[:12], a.manifest.get("finished", "?")[:19],
                         (a.manifest.get("git_commit") or "?")[:10],
                         (cmd if "`" in cmd else f"`{cmd}`") + ("" if recorded else " *(reconstructed)*"), inputs,
                         "**stale**: " + "; ".join(stale) if stale else "current"])
        lines += _table(["artifact", "digest", "finished (UTC)", "git", "made by", "inputs", "inputs now"], rows)
        return lines + [""]

    def render(self) -> str:
        now = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        commit = git_commit()
        body = [f"# dishctl report: run `{self.run}`", "",
                f"Generated {now} by `dishctl report --run {self.run}` (dishctl {__version__}, git "
                f"{(commit or '?')[:10]}) from {len(self.arts)} finished artifacts under `{self.store.root}`. "
                "Nothing here is computed anew: each figure is read from the artifact named beside it; "
                "section 5 gives each artifact's digest, the command that made it and whether its inputs "
                "are still the current ones.", ""]
        for section in (self.policy, self.models, self.comp_tables, self.navigation):
            body += section()
        body += self.lineage()
        return "\n".join(body)


def _read_csv(art: Artifact, name: str) -> list[dict[str, str]]:
    try:
        with open(art.file(name), newline="") as f:
            return list(csv.DictReader(f))
    except ArtifactError:
        return []


def _read_json(art: Artifact, name: str) -> dict[str, Any]:
    try:
        return json.loads(art.file(name).read_text())
    except ArtifactError:
        return {}
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"artifact {art.id}: {name} is not valid JSON ({exc})") from None


def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def _mean_std(xs: list[float], nd: int = 3, signed: bool = False) -> str:
    if not xs:
        return "–"
    mu = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - mu) ** 2 for x in xs) / len(xs))
    return f"{mu:+.{nd}f} ± {sd:.{nd}f}" if signed else f"{mu:.{nd}f} ± {sd:.{nd}f}"


def _cell(r: dict, m: str) -> str:
    if r.get("fell") and m in TRUE_PATH_METRICS:
        return "F"
    v, s = r.get(m), r.get(f"{m}_std")
    if v is None:
        return "–"
    return f"{_f(v)} ± {_f(s)}"


def _paper(paper: dict | None, m: str) -> str:
    """The paper's value of one cell: 'F' where it reports a fall, '–' where it has no such row."""
    if paper is None or m not in paper:
        return "–"
    return "F" if paper[m] is None else _f(paper[m], 3)


def write_report(store: ArtifactStore, run: str, out: Path | None = None) -> Path:
    """Render the run's report into `out` (default <root>/<run>/report/), replacing it atomically."""
    default = store.root / run / REPORT_DIR
    dest = Path(out) if out is not None else default
    rep = Report(store, run, link_in_place=dest.resolve() == default.resolve())
    text = rep.render()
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
        old = None
        if dest.exists():
            old = dest.parent / f".report-old-{os.getpid()}"
            os.replace(dest, old)
        os.replace(tmp, dest)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest / "report.md"


__all__ = ["Report", "write_report", "model_label", "made_by"]
