"""Section 3 of the report: trajectory following, Tables Comp1 (all tasks) and Comp2 (per task)
beside the paper's values, ref-true split into cross-track error and pace, plan-ref / plan-true over
the executed segments, and the path figures."""

from __future__ import annotations

from dishctl.planning.evaluate import METRICS, PAPER_COMP1, PAPER_COMP2
from dishctl.report.cells import MODEL_NAMES, TASKS, cell, model_label, paper_cell, table
from dishctl.report.collect import Report, read_json
from dishctl.store import Artifact

Comp1 = dict[tuple[str, int], tuple[dict, Artifact]]  # (model, iteration) -> (row, artifact)
Comp2 = dict[tuple[str, int, str], tuple[dict, Artifact]]  # (model, iteration, task) -> (row, artifact)


def comp_section(rep: Report) -> list[str]:
    lines = ["## 3. Trajectory following (Table Comp1 and Comp2)", ""]
    arts = rep.of_stage("evaluate")
    if not arts:
        return lines + ["No `evaluate` artifact in this run.", ""]
    c1, c2 = comp_rows(arts)
    order = sorted(c1, key=lambda k: (list(MODEL_NAMES).index(k[0]) if k[0] in MODEL_NAMES else 9, k[1]))
    lines += _comp1_table(rep, c1, order)
    lines += ["", "### Comp2: per task (ours / paper)", ""]
    lines += _comp2_table(c2, order) + [""]
    lines += _split_table(c1, c2, order)
    lines += _segment_table(c1, c2, order)
    return lines + _path_figures(rep, c1, order) + [""]


def comp_rows(arts: list[Artifact]) -> tuple[Comp1, Comp2]:
    """Comp1 rows by (model, iteration) and Comp2 rows by (model, iteration, task), each from the
    evaluate artifact of the highest iteration that has it (artifacts come in iteration order)."""
    c1: Comp1 = {}
    c2: Comp2 = {}
    for a in arts:
        it_a = a.manifest.get("iteration", 1)
        metrics = read_json(a, "metrics.json")  # read once for both tables
        for r in metrics.get("comp1", []):
            c1[(r["model"], int(r.get("iteration", it_a)))] = (r, a)
        for r in metrics.get("comp2", []):
            c2[(r["model"], int(r.get("iteration", it_a)), r["task"])] = (r, a)
    return c1, c2


def _comp1_table(rep: Report, c1: Comp1, order: list[tuple[str, int]]) -> list[str]:
    rows = []
    for k in order:
        r, a = c1[k]
        cells = [cell(r, m) for m in METRICS]
        paper = [paper_cell(PAPER_COMP1.get(k), m) for m in METRICS]
        rows.append([model_label(*k), f"{r['episodes']}", f"{r['falls']}", *cells, *paper, rep.use(a)])
    lines = ["Ours: mean +- std over episodes (metres; recon in units of the feature std); F = the "
             "humanoid fell in some episode of that row (the mean before the fall is in metrics.json). "
             "Paper: Table Comp1 of Ha, Park et al. (2021).", ""]
    return lines + table(["model", "episodes", "falls", "recon", "ref-true", "plan-ref", "plan-true",
                          "paper recon", "paper ref-true", "paper plan-ref", "paper plan-true", "artifact"], rows)


def _comp2_table(c2: Comp2, order: list[tuple[str, int]]) -> list[str]:
    rows = []
    for k in order:
        row = [model_label(*k)]
        for task in TASKS:
            got = c2.get((k[0], k[1], task))
            if got is None:
                row += ["–"] * 3
                continue
            pp = PAPER_COMP2.get((k[0], k[1], task))
            row += [f"{cell(got[0], m)} / {paper_cell(pp, m)}" for m in ("ref_true", "plan_ref", "plan_true")]
        eps = [str(c2[(k[0], k[1], t)][0]["episodes"]) for t in TASKS if (k[0], k[1], t) in c2]
        rows.append(row + ["/".join(eps)])
    hdr = ["model"] + [f"{t}: {m}" for t in TASKS for m in ("ref-true", "plan-ref", "plan-true")] + ["episodes"]
    return table(hdr, rows)


def _split_table(c1: Comp1, c2: Comp2, order: list[tuple[str, int]]) -> list[str]:
    """ref-true split into its cross-track part (what steering with h corrects) and the walker's
    pace against the clip's (which h does not command); evaluate artifacts since 2026-12-17."""
    if not any("ref_cross" in c1[k][0] for k in order):
        return []
    rows = []
    for k in order:
        row = [model_label(*k)]
        for got in [c1.get(k)] + [c2.get((k[0], k[1], t)) for t in TASKS]:
            row += ["–"] * 3 if got is None else [cell(got[0], m) for m in ("ref_true", "ref_cross", "speed")]
        rows.append(row)
    hdr = ["model"] + [f"{t}: {m}" for t in ("all",) + tuple(TASKS) for m in ("ref-true", "cross-track", "speed / clip's")]
    return ["### ref-true: cross-track error and pace", "",
            "ref-true is time-indexed: a walker slower than the clip falls behind along the path even when it "
            "steers onto it. Cross-track = RMS distance from the executed root to the reference path (within "
            "+-3 s); speed = executed path length over the reference's over the same time.", ""] + table(hdr, rows) + [""]


def _segment_table(c1: Comp1, c2: Comp2, order: list[tuple[str, int]]) -> list[str]:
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
                row.append("–" if got is None else f"{cell(got[0], m)} / {cell(got[0], m + '_seg')} / {paper_cell(paper, m)}")
        rows.append(row)
    hdr = ["model"] + [f"{t}: {m}" for t in ("all",) + tuple(TASKS) for m in ("plan-ref", "plan-true")]
    return ["### plan-ref and plan-true: whole plan / executed segment / paper", "",
            "The paper's \"planned trajectory\" can be read two ways: every plan over its whole 5 s horizon "
            "(the tables above), or only the part of each plan that is executed before the next replanning "
            "(the first second at 1 Hz), the plans' segments joined into one trajectory. The paper does not "
            "say which; both are given here, the paper's value last.", ""] + table(hdr, rows) + [""]


def _path_figures(rep: Report, c1: Comp1, order: list[tuple[str, int]]) -> list[str]:
    lines = []
    for k in order:
        files = c1[k][1].manifest.get("files", {})
        for task in TASKS:
            name = next((n for n in (f"paths_{k[0]}_iter{k[1]}_{task}.png", f"paths_{k[0]}_{task}.png")
                         if n in files), None)
            g = rep.fig(c1[k][1], name, f"paths {model_label(*k)} {task}") if name else None
            if g:
                lines.append(g)
    return lines
