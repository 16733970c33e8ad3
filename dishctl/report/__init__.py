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

Modules: `collect` (the run's artifacts, `made_by`, stale inputs), `cells` (numbers, cells, tables),
one module per section (`training`: 1-2, `comparison`: 3, `navigation`: 4, `lineage`: 5), and
`render` (report.md, written atomically).
"""

from dishctl.report.cells import model_label
from dishctl.report.collect import Report, made_by
from dishctl.report.render import REPORT_DIR, render, write_report

__all__ = ["Report", "write_report", "render", "model_label", "made_by", "REPORT_DIR"]
