"""Bad input through the real CLI: one clear line and a non-zero exit, nothing lost, nothing hung.

Each case is one of issue 13's audit findings; `test_bad_inputs_one_line` counts them.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from dishctl.cli import app
from dishctl.errors import ArtifactError
from dishctl.rl.config import ToyEnvConfig
from dishctl.rl.envs import EnvSpec
from dishctl.rl.sampler import LocalSampler, WorkerArgs, WorkerFailure
from dishctl.store import ArtifactKey, ArtifactStore

REPO = Path(__file__).resolve().parent.parent
SMOKE = str(REPO / "configs" / "smoke.yaml")
runner = CliRunner()


def _lines(result) -> list[str]:
    text = result.stderr if result.stderr else result.output
    return [ln for ln in text.splitlines() if ln.strip()]


def _bad_inputs(tmp: Path) -> list[tuple[list[str], str, int]]:
    """(argv, text the one line must contain, exit code): every case stops before any simulation."""
    binary = tmp / "binary.yaml"
    binary.write_bytes(bytes(range(256)) * 4)
    empty = tmp / "empty.yaml"
    empty.write_text("")
    afile = tmp / "afile"
    afile.write_text("not a folder")
    (tmp / "a").mkdir()  # an existing, empty store (a missing root is its own case)
    root = ["--artifacts", str(tmp / "a")]
    s = ["--config", SMOKE, *root]
    return [
        (["collect-rollouts", "--config", str(binary), *root], "not a text YAML file", 2),
        (["collect-rollouts", "--config", str(empty), *root], "config file is empty", 2),
        (["collect-rollouts", "--config", str(tmp), *root], "is a folder", 2),
        (["pipeline", *s, "-L", "99"], "field 'iterations'", 2),
        (["pipeline", *s, "-L", "0"], "field 'iterations'", 2),
        (["collect-rollouts", *s, "--iter", "11"], "--iter 11: the DISH iteration l must be between 1 and 10", 2),
        (["imitate", *s, "--iter", "99"], "--iter 99: the DISH iteration l must be between 1 and 10", 2),
        (["fit-latent", *s, "--iter", "0"], "--iter 0", 2),
        (["imitate", *s, "--set", "imitate.ppo.reward_max=.nan"], "field 'imitate.ppo.reward_max'", 2),
        (["collect-rollouts", *s, "--set", "collect.episode_seconds=.inf"], "field 'collect.episode_seconds'", 2),
        (["navigate", *s, "--set", "navigate.crash_penalty=.inf"], "field 'navigate.crash_penalty'", 2),
        (["navigate", *s, "--set", "evaluate.planner.u_bound=1e400"], "field 'evaluate.planner.u_bound'", 2),
        (["navigate", *s, "--set", "navigate.crash_penalty=1e300"], "field 'navigate.crash_penalty'", 2),
        (["collect-rollouts", *s, "--set", "collect.episode_seconds=1e9"], "field 'collect.episode_seconds'", 2),
        (["imitate", *s, "--set", "env.episode_seconds=1e9"], "field 'env.episode_seconds'", 2),
        (["artifacts", "verify", "--artifacts", str(tmp / "typo")], "no such folder", 2),
        (["collect-rollouts", "--config", SMOKE, "--artifacts", str(afile)], "is a file, not a folder", 2),
        (["artifacts", "ls", "--artifacts", str(afile)], "is a file, not a folder", 2),
        (["navigate", *s, "--run", "paper", "--map", "bugtrap.yaml"], "dishctl imitate --run paper --iter 1", 2),
        (["fit-latent", *s], "dishctl collect-rollouts --run smoke --iter 1", 2),
        (["navigate", *s, "--map", "nope"], "nope", 2),
        (["artifacts", "show", "x/iter-1/imitate", *root], "not found", 2),
        (["imitate", *s, "--iter", "abc"], "Invalid value for '--iter'", 2),  # typer's own, in our one line
        (["artifacts", "ls", "--bogus", *root], "No such option: --bogus", 2),
        (["imitate", *s, "--run", "smoke", "--set", "run=other"], "--set run=other: set run with --run other", 2),
        (["pipeline", *s, "--set", "artifact_root=/elsewhere"], "set artifact_root with --artifacts /elsewhere", 2),
    ] + ([(["fit-latent", *s, "--device", "cuda"], "--device cuda", 2)] if not torch.cuda.is_available() else [])


def test_bad_inputs_one_line(tmp_path):
    cases = _bad_inputs(tmp_path)
    clear = 0
    for argv, needle, code in cases:
        t0 = time.perf_counter()
        result = runner.invoke(app, argv)
        lines = _lines(result)
        assert result.exit_code == code, (argv, result.output)
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in result.output, (argv, lines)
        assert time.perf_counter() - t0 < 30, argv  # refused before any simulation
        clear += 1
    assert clear == len(cases) >= 22


def test_video_extra_checked_before_simulation(tmp_path):
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg  # noqa: F401
        pytest.skip("the video extra is installed")
    except ImportError:
        pass
    t0 = time.perf_counter()
    result = runner.invoke(app, ["navigate", "--config", SMOKE, "--artifacts", str(tmp_path), "--video", "x.mp4"])
    assert result.exit_code == 3 and "imageio" in _lines(result)[0] and len(_lines(result)) == 1
    assert time.perf_counter() - t0 < 10


def test_frozen_reference_survives_a_mistyped_map(tmp_path):
    """The audit's first case: `navigate --run reference --map bugtrap.yaml` replaced the shipped result."""
    src = REPO / "artifacts" / "reference"
    dst = tmp_path / "reference"
    for name in ("imitate", "fit-latent-dish", "navigate-bugtrap-particle-dish"):
        shutil.copytree(src / "iter-1" / name, dst / "iter-1" / name)
    ArtifactStore(tmp_path).freeze("reference")
    manifest = (dst / "iter-1/navigate-bugtrap-particle-dish/manifest.json").read_bytes()
    result = runner.invoke(app, ["navigate", "--run", "reference", "--iter", "1", "--map", "bugtrap.yaml",
                                 "--artifacts", str(tmp_path)])
    lines = _lines(result)
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert "frozen run 'reference'" in lines[0] and "reference/iter-1/navigate-bugtrap-particle-dish" in lines[0]
    assert "navigate.map" not in lines[0]  # 'bugtrap.yaml' and 'bugtrap' are the same map
    assert (dst / "iter-1/navigate-bugtrap-particle-dish/manifest.json").read_bytes() == manifest
    assert not list(dst.glob("iter-1/.replaced*")) and not list(dst.rglob(".lock*"))


def test_ls_keeps_ids_whole_at_80_columns_and_has_json(tmp_path):
    store = ArtifactStore(tmp_path)
    key = ArtifactKey("reference", 1, "navigate", "cluttered-particle-dish")
    with store.writer(key, {"a": 1}) as w:
        (w.dir / "x").write_bytes(b"1")
        w.metrics.update(success_rate=0.0, path_length_m=3.1, contacts=2, fell=1, extra_metric=5.0)
    bad = store.path_of(ArtifactKey("r", 1, "imitate"))
    bad.mkdir(parents=True)
    (bad / "manifest.json").write_text("{}")
    env = {"COLUMNS": "80"}
    result = runner.invoke(app, ["artifacts", "ls", "--artifacts", str(tmp_path)], env=env)
    assert result.exit_code == 0, result.output
    assert key.id in result.output and "corrupt" in result.output
    assert max(len(ln) for ln in result.output.splitlines()) <= 80
    js = runner.invoke(app, ["artifacts", "ls", "--json", "--artifacts", str(tmp_path)])
    rows = {r["id"]: r for r in json.loads(js.stdout)}
    assert rows[key.id]["status"] == "complete" and rows[key.id]["metrics"]["contacts"] == 2
    assert rows["r/iter-1/imitate"]["status"] == "corrupt"
    assert runner.invoke(app, ["artifacts", "verify", "--artifacts", str(tmp_path)]).exit_code == 1


def test_gc_and_freeze_commands(tmp_path):
    store = ArtifactStore(tmp_path)
    key = ArtifactKey("r", 1, "imitate")
    for v in (1, 2):
        with store.writer(key, {"v": v}) as w:
            (w.dir / "x").write_bytes(b"%d" % v)
    assert runner.invoke(app, ["artifacts", "freeze", "r", "--artifacts", str(tmp_path)]).exit_code == 0
    assert store.is_frozen("r")
    dry = runner.invoke(app, ["artifacts", "gc", "--dry-run", "--artifacts", str(tmp_path)])
    assert dry.exit_code == 0 and "1 replaced artifacts" in dry.output and store.replaced()
    assert runner.invoke(app, ["artifacts", "gc", "--artifacts", str(tmp_path)]).exit_code == 0
    assert not store.replaced() and store.get(key.id)


def test_pybullet_noise_is_captured_and_shown_with_verbose(tmp_path):
    """A stage's C-level output (pybullet banner, b3Warning/urdfdom) never reaches the terminal."""
    code = ("import sys; from dishctl import cli\n"
            "sys.argv = ['dishctl'] + sys.argv[1:]\n"
            "cli.app()\n")
    args = ["play", "--episodes", "1", "--seconds", "0.1", "--artifacts", str(tmp_path)]
    quiet = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert quiet.returncode == 0, quiet.stderr
    both = quiet.stdout + quiet.stderr
    assert "survived" in quiet.stdout and "b3Warning" not in both and "urdfdom" not in both
    assert "pybullet build time" not in both
    loud = subprocess.run([sys.executable, "-c", code, "--verbose", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=120)
    assert loud.returncode == 0 and "b3Warning" in loud.stdout + loud.stderr


# ---------------------------------------------------------------------- workers fail fast
def _collect(tmp_path: Path, *extra: str, timeout: float = 150) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "dishctl.cli", "collect-rollouts", "--config", SMOKE,
                          "--artifacts", str(tmp_path), "--set", "collect.workers=2", *extra],
                         capture_output=True, text=True, cwd=REPO, timeout=timeout)
    return res, time.perf_counter() - t0


def test_collect_worker_error_is_raised_once_not_restarted(tmp_path):
    res, secs = _collect(tmp_path, "--policy", "deepmimic:nope")
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1 and "deepmimic:nope" in lines[0], res.stderr
    assert "Traceback" not in res.stderr + res.stdout and secs < 120


def test_collect_with_a_truncated_policy_fails_once(tmp_path):
    """latest.pt truncated *before* its manifest was written (so the digest matches): the worker's
    load error reaches the parent once; truncated after, the digest check refuses it at once."""
    store = ArtifactStore(tmp_path)
    with store.writer(ArtifactKey("smoke", 1, "imitate"), {"x": 1}) as w:
        torch.save({"w": torch.ones(1000)}, w.dir / "latest.pt")
        data = (w.dir / "latest.pt").read_bytes()
        (w.dir / "latest.pt").write_bytes(data[: len(data) // 2])
    res, secs = _collect(tmp_path)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1 and "latest.pt" in lines[0], res.stderr
    assert secs < 120
    p = store.path_of(ArtifactKey("smoke", 1, "imitate")) / "latest.pt"
    p.write_bytes(p.read_bytes()[:-10])
    res, _ = _collect(tmp_path)
    assert res.returncode == 2 and "size" in res.stderr and "latest.pt" in res.stderr


def test_sampler_worker_that_cannot_start_fails_fast():
    args = [WorkerArgs(EnvSpec("nope", {}), 2, i, 7, [-1.0, 0.0, 1.0], [0, 1, 2]) for i in range(2)]
    t0 = time.perf_counter()
    with pytest.raises(WorkerFailure, match="could not start: imitate.env_kind: unknown environment kind 'nope'") as exc:
        LocalSampler(args, timeout_s=30, max_restarts=20).close()
    assert "\n" not in str(exc.value) and "Traceback" in (exc.value.detail or "")
    assert time.perf_counter() - t0 < 60


def test_sampler_deterministic_error_raised_once_not_restarted():
    spec = EnvSpec("toy", ToyEnvConfig(n_s=8).model_dump())
    bad = {"layers": [], "s_mean": 0.0, "s_std": 1.0, "a_mean": None, "a_std": None, "noise": 0.1, "rate": 0.5}
    with LocalSampler([WorkerArgs(spec, 1, 0, 7, [-1.0, 0.0, 1.0], [0, 1, 2])], timeout_s=30) as local:
        local.reseed(0)
        with pytest.raises(WorkerFailure, match="sampler worker 0 raised") as exc:
            local.sample(bad, 5)
        assert local.restarts == 0 and "\n" not in str(exc.value)


# ---------------------------------------------------------------------- permission denied
def _file_modes_bind() -> list[str]:
    """A command prefix under which file modes bind. Root ignores them (CAP_DAC_OVERRIDE), and these
    tests run as root in CI: drop that and CAP_DAC_READ_SEARCH from the child with setpriv, so a
    folder of mode 000 is as unreadable to it as another user's is to a researcher."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root without setpriv (util-linux): no way to make a folder unreadable to root")
    prefix = [setpriv, "--bounding-set", "-dac_override,-dac_read_search"]
    if subprocess.run([*prefix, "true"], capture_output=True).returncode != 0:
        pytest.skip("setpriv cannot drop capabilities here (no CAP_SETPCAP)")
    return prefix


_CHILD = """
import json, sys
from typer.testing import CliRunner
from dishctl.cli import app
runner = CliRunner()
out = []
for argv in json.loads(sys.argv[1]):
    r = runner.invoke(app, argv)
    out.append([r.exit_code, r.stdout, r.stderr])
print("RESULTS" + json.dumps(out))
"""


def test_permission_denied_is_one_line_naming_the_folder(tmp_path):
    """Unreadable artifact folders and files, unwritable roots and iteration folders (the audit saw
    PermissionError tracebacks as a non-root user): one line each, and `ls` / `verify` go on."""
    prefix = _file_modes_bind()
    store = ArtifactStore(tmp_path / "a")
    for run, stage, name in (("smoke", "imitate", "latest.pt"), ("smoke", "collect-rollouts", "rollouts.h5"),
                             ("other", "imitate", "latest.pt"), ("iterro", "imitate", "latest.pt")):
        with store.writer(ArtifactKey(run, 1, stage), {"x": 1}) as w:
            (w.dir / name).write_bytes(b"not read before the check")
    a = tmp_path / "a"
    (a / "smoke/iter-1/collect-rollouts/rollouts.h5").chmod(0)
    (a / "iterro/iter-1").chmod(0o555)
    (tmp_path / "ro").mkdir(0o555)
    s = ["--config", SMOKE]
    cases = [  # (argv, texts the one line must contain)
        (["collect-rollouts", *s, "--artifacts", str(a)], ["smoke/iter-1/imitate", "cannot read its folder",
                                                            "Permission denied"]),
        (["artifacts", "show", "smoke/iter-1/imitate", "--artifacts", str(a)], ["cannot read its folder"]),
        (["fit-latent", *s, "--artifacts", str(a)], ["rollouts.h5", "unreadable (Permission denied)"]),
        (["imitate", *s, "--artifacts", str(tmp_path / "ro")], ["cannot create its folder or lock",
                                                                 "Permission denied", str(tmp_path / "ro")]),
        (["collect-rollouts", *s, "--run", "iterro", "--artifacts", str(a)],
         [str(a / "iterro/iter-1/.partial-collect-rollouts"), "Permission denied"]),
    ]
    listing = [["artifacts", "ls", "--json", "--artifacts", str(a)], ["artifacts", "verify", "--artifacts", str(a)]]
    (a / "smoke/iter-1/imitate").chmod(0)
    try:
        t0 = time.perf_counter()
        child = subprocess.run([*prefix, sys.executable, "-c", _CHILD, json.dumps([c for c, _ in cases] + listing)],
                               capture_output=True, text=True, cwd=REPO, timeout=300)
    finally:
        for p in (a / "smoke/iter-1/imitate", a / "iterro/iter-1", tmp_path / "ro"):
            p.chmod(0o755)
    assert child.returncode == 0 and "RESULTS" in child.stdout, child.stderr[-2000:]
    results = json.loads(child.stdout.split("RESULTS", 1)[1])
    for (argv, needles), (code, _, stderr) in zip(cases, results):
        lines = [ln for ln in stderr.splitlines() if ln.strip()]
        assert code == 2 and len(lines) == 1 and "Traceback" not in stderr, (argv, stderr)
        assert all(n in lines[0] for n in needles), (argv, lines[0])
    assert time.perf_counter() - t0 < 120  # every case stopped before any simulation
    (ls_code, ls_out, _), (v_code, v_out, v_err) = results[len(cases):]
    rows = {r["id"]: r for r in json.loads(ls_out)}
    assert ls_code == 0 and rows["other/iter-1/imitate"]["status"] == "complete"
    assert rows["smoke/iter-1/imitate"]["status"] == "corrupt"
    assert rows["smoke/iter-1/imitate"]["problem"] == "unreadable folder (Permission denied)"
    assert v_code == 1 and "4 artifacts checked, 2 corrupt" in v_out
    assert "smoke/iter-1/imitate: manifest: unreadable folder (Permission denied)" in v_err
    assert "smoke/iter-1/collect-rollouts: rollouts.h5: unreadable (Permission denied)" in v_err


def test_a_collection_that_gives_no_windows_is_refused_in_one_line(tmp_path):
    root = ["--config", SMOKE, "--artifacts", str(tmp_path / "a"), "--run", "s"]
    result = runner.invoke(app, ["collect-rollouts", *root, "--policy", "deepmimic:humanoid3d_walk",
                                 "--set", "collect.episode_seconds=0.1"])
    lines = _lines(result)
    assert result.exit_code == 2 and len(lines) == 1 and "gave 0 windows" in lines[0], result.output
    assert not (tmp_path / "a" / "s" / "iter-1" / "collect-rollouts").exists()  # nothing finished


# ---------------------------------------------------------------------- issue 41's last rough edges
def test_usage_error_is_one_red_line_not_a_box():
    res = subprocess.run([sys.executable, "-m", "dishctl.cli", "collect-rollouts", "--iter", "abc"], capture_output=True,
                         text=True, cwd=REPO, timeout=60)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: Invalid value for '--iter'"), res.stderr
    assert "--help" in lines[0] and not res.stdout and "╭" not in res.stderr


def test_second_pipeline_on_a_run_says_who_holds_it(tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from dishctl.store import ArtifactStore\n"
         "with ArtifactStore(sys.argv[1]).run_lock('smoke'):\n    print('locked', flush=True); time.sleep(60)",
         str(tmp_path)], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        t0 = time.perf_counter()
        res = runner.invoke(app, ["pipeline", "--config", SMOKE, "--artifacts", str(tmp_path)])
        lines = _lines(res)
        assert res.exit_code == 2 and len(lines) == 1, res.output
        assert f"run 'smoke' is in use by another dishctl process (pid {holder.pid} on " in lines[0]
        assert ", since 20" in lines[0] and time.perf_counter() - t0 < 30
        assert not (tmp_path / "smoke").exists()  # nothing ran
    finally:
        holder.kill()
        holder.wait()


def test_run_lock_waits_for_the_holder_then_is_taken(tmp_path):
    import threading

    store = ArtifactStore(tmp_path)
    with pytest.raises(ArtifactError, match="is in use"), store.run_lock("r"), ArtifactStore(tmp_path).run_lock("r"):
        pass
    released = threading.Event()

    def hold() -> None:
        with store.run_lock("r"):
            released.wait(0.5)

    t = threading.Thread(target=hold)
    t.start()
    time.sleep(0.1)
    with ArtifactStore(tmp_path, lock_wait_s=20).run_lock("r"):  # waits out the holder's 0.5 s
        pass
    t.join()
    with store.run_lock("other"), store.run_lock("r"):  # runs do not share a lock
        pass


@pytest.mark.parametrize("damage", ["truncated", "garbage", "objects"])
def test_corrupt_checkpoint_is_named_in_our_words(tmp_path, damage):
    from dishctl.latent.io import load_model
    from dishctl.rl.checkpoint import load_checkpoint
    from dishctl.store import load_torch

    p = tmp_path / "latest.pt"
    torch.save({"w": torch.ones(1000)}, p)
    if damage == "truncated":
        p.write_bytes(p.read_bytes()[:2000])
    elif damage == "garbage":
        p.write_bytes(os.urandom(3000))
    else:
        torch.save({"f": print}, p)
    want = "holds Python objects besides tensors" if damage == "objects" else "is corrupt or truncated"
    for load in (load_checkpoint, load_model, lambda q: load_torch(q, "checkpoint")):
        with pytest.raises(ArtifactError) as exc:
            load(p)
        msg = str(exc.value)
        assert str(p) in msg and want in msg and "\n" not in msg, msg
        assert "weights_only" not in msg and "PyTorch" not in msg and "trust" not in msg, msg


def test_play_on_a_corrupt_policy_checkpoint_is_one_line(tmp_path):
    store = ArtifactStore(tmp_path)
    with store.writer(ArtifactKey("smoke", 1, "imitate"), {"x": 1}) as w:
        (w.dir / "latest.pt").write_bytes(os.urandom(4096))  # damaged before its manifest: the digest matches
    res = runner.invoke(app, ["play", "--policy", "smoke/iter-1/imitate", "--episodes", "1", "--seconds", "0.1",
                              "--artifacts", str(tmp_path)])
    lines = _lines(res)
    assert res.exit_code == 2 and len(lines) == 1 and "latest.pt" in lines[0], res.output
    assert "is corrupt or truncated" in lines[0] and "weights_only" not in res.output
