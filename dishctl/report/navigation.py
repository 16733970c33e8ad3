"""Section 4 of the report: navigation (success, time to goal, path length, collisions, falls and
clearance per map, planner, model and goal distance)."""

from __future__ import annotations

from typing import Any

from dishctl.report.cells import fmt, mean_std, model_label, table
from dishctl.report.collect import Report, read_json
from dishctl.store import Artifact


def navigation_section(rep: Report) -> list[str]:
    lines = ["## 4. Navigation", ""]
    arts = rep.of_stage("navigate")
    if not arts:
        return lines + ["No `navigate` artifact in this run.", ""]
    rows, figs = [], []
    for a in arts:
        m = read_json(a, "metrics.json")
        cfg = a.manifest.get("config", {}).get("navigate", {})
        goal = _goal_distance(cfg)
        rows.append(_navigation_row(rep, a, m, cfg, goal))
        g = rep.fig(a, "navigate.png", f"{m.get('map')} {cfg.get('planner_kind')} {cfg.get('model')}, goal distance {goal}")
        if g:
            figs.append(g)
    lines += table(["map", "planner", "model", "goal distance", "success", "time to goal [s]", "path [m]", "collisions",
                    "falls", "min clearance [m]", "artifact"], rows)
    lines += ["", "Success = goal reached with no fall (collisions counted separately). Goal distance: the "
              "reward's -|p_goal - p|^2 (the paper's), or the option `navigate.goal_distance: geodesic` (the squared "
              "length of the shortest route round the obstacles at the given extra clearance; not the paper's); a running start "
              "(`navigate.lead_in_s`) walks the humanoid in from behind the start first, over at most that long: where the map leaves "
              "less room behind the start (the bug trap's closed end), it is shortened to the free length. Paper: the "
              "bug trap and the cluttered map are solved by DISH (Fig. 'planning'), no rates given.", ""]
    return lines + figs + [""]


def _goal_distance(cfg: dict[str, Any]) -> str:
    """The goal distance a navigate config used (its older flat form too), and its running start."""
    gd = cfg.get("goal_distance", {})
    gd = gd if isinstance(gd, dict) else {"kind": gd, "route_margin": cfg.get("route_margin", 0.0)}
    goal = (f"geodesic, margin {fmt(gd.get('route_margin', 0.0), 2)} m" if gd.get("kind") == "geodesic"
            else "euclidean (paper)")
    if float(cfg.get("lead_in_s", 0.0) or 0.0) > 0:
        goal += f"; running start {fmt(cfg['lead_in_s'], 1)} s"
    return goal


def _navigation_row(rep: Report, a: Artifact, m: dict[str, Any], cfg: dict[str, Any], goal: str) -> list[Any]:
    s = m.get("summary", {})
    eps = m.get("episodes", [])
    ttg = [e["time_to_goal"] for e in eps if e.get("success") and e.get("time_to_goal") is not None]
    it = a.manifest.get("iteration", 1)
    return [m.get("map", cfg.get("map")), cfg.get("planner_kind", "?"), model_label(cfg.get("model", "?"), it), goal,
            f"{s.get('successes', 0)}/{s.get('episodes', len(eps))}", mean_std(ttg, 1) if ttg else "–",
            fmt(s.get("path_length_mean"), 1), s.get("collisions", "–"), s.get("falls", "–"),
            fmt(s.get("min_clearance"), 2), rep.use(a)]
