"""The product benchmarks in one run, one table of ratios (`make bench`).

    .venv/bin/python -m benchmarks.run [--out FILE] [--only sim,fit,planner,workers,ppo] [--budget-s 600]

Each benchmark is its own script in this folder, run here as a subprocess with small settings (the
commands are printed in the report) so that all of them fit in about 10 minutes on 2 cores:

  sim      sim_throughput.py    our env against pybullet's DeepMimic port and bare stepSimulation
  fit      latent_throughput.py the APIAE fit step against the naive port of the authors' graph
  planner  planner.py           the particle planner against pytorch-mppi (optional peer), also with
                                the same folded dynamics given to both
  workers  episode_workers.py   evaluate and navigate with 2 workers against 1 (wall, same metrics)
  ppo      ppo_throughput.py    the imitate loop against the bare env in the same processes (1 and 2
                                workers), and against Stable-Baselines3's PPO (optional peer)

Every ratio is against a baseline measured in the same run by the same script; absolute rates
differ between machines, so each row carries the 1-minute load average at its start (other
processes share the cores and move the ratios). A peer that is not installed, a benchmark that
fails or runs past its share of the budget (what is left of --budget-s, shared by the benchmarks
still to run) gives a row that says so. The table and the raw numbers (each script's parsed
results and its output) go to `--out`, by default ~/.cache/dishctl/bench-<UTC time>.md, outside
the repository.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent


@dataclass
class Row:
    benchmark: str
    compared: str
    ratio: str
    rates: str
    load: float | None


@dataclass
class Result:
    name: str
    command: list[str]
    rc: int | None  # None: killed at its time limit
    wall_s: float
    load_start: float
    output: str
    rows: list[Row] = field(default_factory=list)
    numbers: dict = field(default_factory=dict)


def _run(name: str, script: str, args: list[str], timeout_s: float) -> Result:
    cmd = [sys.executable, str(HERE / script), *args]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    load, t0 = os.getloadavg()[0], time.perf_counter()
    # its own process group, so that a benchmark past its time takes its worker processes with it
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    rc: int | None
    try:
        out, err = p.communicate(timeout=timeout_s)
        rc = p.returncode
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
        rc = None
    except BaseException:  # Ctrl-C: the group does not get the terminal's signal
        os.killpg(p.pid, signal.SIGKILL)
        raise
    if rc != 0:
        out += f"\n[stderr]\n{err}"
    return Result(name, [Path(sys.executable).name, str(Path(cmd[1]).relative_to(ROOT)), *args], rc,
                  time.perf_counter() - t0, load, out)


def _failed(r: Result, what: str) -> list[Row]:
    why = f"timed out after {r.wall_s:.0f} s" if r.rc is None else f"failed (exit {r.rc}; output in the report)"
    return [Row(r.name, what, why, "", r.load_start)]


def _f(x: float, unit: str = "") -> str:
    return f"{x:,.0f}{unit}" if x >= 100 else f"{x:.1f}{unit}"


# -- one function per benchmark: run it small, read its printed results ------------------------------

def bench_sim(timeout_s: float) -> Result:
    r = _run("sim", "sim_throughput.py", ["--steps", "150", "--rounds", "2", "--skip", "ours_pd120"], timeout_s)
    rates = {k: float(v) for k, v in re.findall(r"^  (ours|port|bare|bare_spd)\s+([\d.]+)\s+rounds:", r.output, re.M)}
    ratios = {k: float(v) for k, v in re.findall(r"^  ours / (port|bare)\s+=\s+([\d.]+)(?:x|%)", r.output, re.M)}
    if "bare" in ratios:
        ratios["bare"] /= 100  # printed as a percentage
    r.numbers = {"control_steps_per_cpu_s": rates, "ratio_ours_over": ratios}
    if r.rc != 0 or "ours" not in rates:
        r.rows = _failed(r, "our env vs pybullet's port")
        return r
    unit = " control steps/CPU-s"
    if "port" in ratios:
        r.rows.append(Row("sim", "our env vs pybullet's DeepMimic port", f"{ratios['port']:.2f}x",
                          f"ours {_f(rates['ours'])}, port {_f(rates['port'])}{unit}", r.load_start))
    else:
        r.rows.append(Row("sim", "our env vs pybullet's DeepMimic port", "port not available", "", r.load_start))
    r.rows.append(Row("sim", "our env vs bare stepSimulation (the ceiling)", f"{ratios.get('bare', float('nan')):.2f}x",
                      f"ours {_f(rates['ours'])}, bare {_f(rates.get('bare', float('nan')))}{unit}", r.load_start))
    return r


def bench_ppo(timeout_s: float) -> Result:
    r = _run("ppo", "ppo_throughput.py",
             ["--env", "humanoid", "--batch", "1024", "--iters", "1", "--bare-steps", "200", "--no-ray", "--sb3"], timeout_s)
    data = None
    for line in reversed(r.output.splitlines()):
        if line.startswith("{"):
            data = json.loads(line)
            break
    if data is None:
        r.rows = _failed(r, "imitate loop vs bare env, vs SB3")
        return r
    r.numbers = data
    for key, n in (("localx1", 1), ("localx2", 2)):
        lp = data["loop"].get(key)
        what = f"imitate loop, {n} worker{'s' if n > 1 else ''}, vs bare env (replayed actions, {n} process{'es' if n > 1 else ''})"
        if lp is None:
            r.rows.append(Row("ppo", what, "failed (output in the report)", "", r.load_start))
            continue
        bare = 0.5 * (lp["bare_before"]["replay"] + lp["bare_after"]["replay"])
        r.rows.append(Row("ppo", what, f"{lp['ratio_replay']:.2f}x",
                          f"loop {_f(lp['samples_per_s'])} samples/s, bare {_f(bare)} steps/s", lp.get("load_avg")))
    peer = data.get("sb3")
    what = "imitate loop vs Stable-Baselines3 PPO (2 processes, same batch and net)"
    if peer:
        r.rows.append(Row("ppo", what, f"{peer['ratio']:.2f}x", f"ours {_f(peer['ours_samples_per_s'])}, "
                          f"SB3 {_f(peer['sb3_samples_per_s'])} samples/s", peer.get("load_avg")))
    elif "sb3: skipped" in r.output:
        r.rows.append(Row("ppo", what, "SB3 not installed (pip install stable-baselines3)", "", None))
    else:
        r.rows.append(Row("ppo", what, "no result (output in the report)", "", None))
    return r


def bench_fit(timeout_s: float) -> Result:
    r = _run("fit", "latent_throughput.py", ["--rounds", "1", "--reps", "2", "--no-breakdown",
                                              "--rows", "naive,dish,dish-envelope", "--threads", "2"], timeout_s)
    pat = r"^(naive|dish[\w-]*)\s+(\d+)\s+(\w+)\s+(\w+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s*$"
    rows = [dict(impl=m[0], threads=int(m[1]), parallel=m[2], omp=m[3], step_ms=float(m[4]), windows_per_s=float(m[5]),
                 x_naive=float(m[6]), x_best_naive=float(m[7])) for m in re.findall(pat, r.output, re.M)]
    r.numbers = {"rows": rows}
    naive = next((x for x in rows if x["impl"] == "naive"), None)
    if r.rc != 0 or naive is None:
        r.rows = _failed(r, "fit step vs naive")
        return r
    for impl, what in (("dish", "fit step (what fit runs) vs naive, standard-normal windows"),
                       ("dish-envelope", "fit step, envelope gradient, vs naive")):
        x = next((x for x in rows if x["impl"] == impl and x["parallel"] == "shards"), None)
        if x is not None:
            r.rows.append(Row("fit", what, f"{x['x_naive']:.2f}x", f"{impl} {_f(x['windows_per_s'])}, naive "
                              f"{_f(naive['windows_per_s'])} windows/s", r.load_start))
    return r


def bench_planner(timeout_s: float) -> Result:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "planner.json"
        r = _run("planner", "planner.py", ["--seconds", "1.5", "--out", str(out)], timeout_s)
        data = json.loads(out.read_text()) if out.exists() else None
    if data is None:
        r.rows = _failed(r, "planner vs pytorch-mppi")
        return r
    r.numbers = data
    rows, load = data["rows"], data.get("loadavg_1min")
    if "mppi" not in rows:
        r.rows.append(Row("planner", "particle planner vs pytorch-mppi", "pytorch-mppi not installed (pip install pytorch-mppi)",
                          f"ours {_f(rows['pf_rollout']['plans_per_s'])} plans/s", load))
        return r
    n, k = data["particles"], data["horizon"]
    for ours, peer, what in (("pf_rollout", "mppi", f"particle planner vs pytorch-mppi ({n} x {k}, DISH model)"),
                             ("pf_rollout_folded", "mppi_folded", "the same, folded dynamics given to both")):
        a, b = rows[ours]["plans_per_s"], rows[peer]["plans_per_s"]
        r.rows.append(Row("planner", what, f"{a / b:.2f}x", f"ours {_f(a)}, pytorch-mppi {_f(b)} plans/s", load))
    return r


def bench_workers(timeout_s: float) -> Result:
    r = _run("workers", "episode_workers.py", ["--workers", "2"], timeout_s)
    pat = (r"^(evaluate|navigate)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)x\s+(True|False)\s+([\d.]+) / ([\d.]+)"
           r"(?:\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)x\s+([\d.]+))?")
    found = re.findall(pat, r.output, re.M)
    r.numbers = {"rows": [dict(row=m[0], episodes=int(m[1]), wall_1_s=float(m[2]), wall_2_s=float(m[3]), ratio=float(m[4]),
                               same_metrics=m[5] == "True", load_before=float(m[6]), load_after=float(m[7]),
                               **({"cpu_1_s": float(m[8]), "cpu_2_s": float(m[9]), "free_core_ratio": float(m[10]),
                                   "cores_got": float(m[11])} if m[8] else {})) for m in found]}
    if r.rc != 0 or not found:
        r.rows = _failed(r, "evaluate / navigate, 2 workers vs 1")
        return r
    for x in r.numbers["rows"]:
        free = f"; with a free core per worker {x['free_core_ratio']:.2f}x" if "free_core_ratio" in x else ""
        r.rows.append(Row(x["row"], f"{x['episodes']} episodes, 2 workers vs 1 (wall)", f"{x['ratio']:.2f}x",
                          f"1 worker {x['wall_1_s']:.1f} s, 2 workers {x['wall_2_s']:.1f} s{free}; same metrics: "
                          f"{'yes' if x['same_metrics'] else 'NO'}", x["load_before"]))
    return r


#: name -> (function, its share of the budget), in the order they run; time a benchmark leaves
#: unused goes to the ones after it (the PPO loop, last, is the longest)
BENCHMARKS = {"sim": (bench_sim, 0.10), "fit": (bench_fit, 0.15), "planner": (bench_planner, 0.10),
              "workers": (bench_workers, 0.25), "ppo": (bench_ppo, 0.40)}


def table(results: list[Result]) -> str:
    lines = ["| benchmark | compared | ratio | rates | load (1 min) |", "|---|---|---|---|---|"]
    for res in results:
        for row in res.rows:
            load = "" if row.load is None else f"{row.load:.2f}"
            lines.append(f"| {row.benchmark} | {row.compared} | {row.ratio} | {row.rates} | {load} |")
    return "\n".join(lines)


def _commit() -> str:
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                               text=True).stdout.strip()
        return sha + (" (with uncommitted changes)" if dirty else "")
    except OSError:
        return "unknown"


def report(results: list[Result], started: dt.datetime, wall_s: float) -> str:
    head = (f"# dishctl benchmarks, {started:%Y-%m-%d %H:%M} UTC\n\ncommit {_commit()}; {os.cpu_count()} cores; "
            f"{wall_s:.0f} s in all; ratios against a baseline measured in the same run.\n")
    raw = []
    for r in results:
        status = "timed out" if r.rc is None else f"exit {r.rc}"
        raw.append(f"## {r.name}: {' '.join(r.command)}\n\n{status}, {r.wall_s:.0f} s, load {r.load_start:.2f} at the start\n\n"
                   f"```json\n{json.dumps(r.numbers, indent=1)}\n```\n\n```text\n{r.output.rstrip()}\n```\n")
    return head + "\n" + table(results) + "\n\n# Raw numbers and output\n\n" + "\n".join(raw)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="report file (default ~/.cache/dishctl/bench-<UTC time>.md)")
    ap.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(BENCHMARKS)}")
    ap.add_argument("--budget-s", type=float, default=600.0, help="wall-clock budget, shared out among the benchmarks")
    args = ap.parse_args(argv)
    names = list(BENCHMARKS) if args.only is None else args.only.split(",")
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        ap.error(f"unknown benchmark {unknown[0]!r} (one of {', '.join(BENCHMARKS)})")
    started = dt.datetime.now(dt.timezone.utc)
    out = args.out or Path.home() / ".cache" / "dishctl" / f"bench-{started:%Y%m%dT%H%M%SZ}.md"
    names = [n for n in BENCHMARKS if n in names]
    t0, results = time.perf_counter(), []
    for i, name in enumerate(names):
        fn, part = BENCHMARKS[name]
        left = args.budget_s - (time.perf_counter() - t0)
        timeout = max(30.0, left * part / sum(BENCHMARKS[n][1] for n in names[i:]))
        print(f"{name} (at most {timeout:.0f} s) ...", file=sys.stderr, flush=True)
        results.append(fn(timeout))
    wall = time.perf_counter() - t0
    print(table(results))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(report(results, started, wall))
    print(f"\n{wall:.0f} s; table and raw numbers in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
