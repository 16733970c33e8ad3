"""Section 5 of the report: every artifact a number was read from, its digest, the git commit and
command that made it, its inputs, and whether they are still the current ones."""

from __future__ import annotations

from dishctl.report.cells import table
from dishctl.report.collect import Report, made_by


def lineage_section(rep: Report) -> list[str]:
    lines = ["## 5. Lineage", "",
             "Every artifact a number above was read from. `made by`: the command recorded in the "
             "manifest; *(reconstructed)* for artifacts made before commands were recorded (their "
             "exact options are in artifacts/reference/README.md and the manifest's config).", ""]
    rows = []
    for aid in sorted(rep.used):
        a = rep.used[aid]
        cmd, recorded = made_by(a)
        stale = rep.stale_inputs(a)
        inputs = ", ".join(f"{i['id']} ({i['digest'][:12]}{', its own earlier version' if i['id'] == aid else ''})"
                           for i in a.manifest.get("inputs", [])) or "–"
        rows.append([f"`{aid}`", a.digest[:12], a.manifest.get("finished", "?")[:19],
                     (a.manifest.get("git_commit") or "?")[:10],
                     (cmd if "`" in cmd else f"`{cmd}`") + ("" if recorded else " *(reconstructed)*"), inputs,
                     "**stale**: " + "; ".join(stale) if stale else "current"])
    lines += table(["artifact", "digest", "finished (UTC)", "git", "made by", "inputs", "inputs now"], rows)
    return lines + [""]
