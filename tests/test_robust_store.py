"""The store under replacement, freezing, two writers and damaged inputs (issue 13's audit cases)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from dishctl.errors import ArtifactError, DataError
from dishctl.store import ArtifactKey, ArtifactStore

REPO = Path(__file__).resolve().parent.parent


def _write(store, key, cfg, inputs=(), force=False, payload=b"abc"):
    with store.writer(key, cfg, list(inputs), seed=1, force=force) as w:
        (w.dir / "payload.bin").write_bytes(payload)
    return w.artifact


def test_replaced_artifact_is_kept_until_gc(tmp_path):
    store = ArtifactStore(tmp_path)
    key = ArtifactKey("r", 1, "fit-latent", "dish")
    old = _write(store, key, {"lr": 1e-3}, payload=b"hours of work")
    new = _write(store, key, {"lr": 2e-3}, payload=b"new")
    kept = tmp_path / new.manifest["extra"]["replaced"]["kept_at"]
    assert (kept / "payload.bin").read_bytes() == b"hours of work"
    assert json.loads((kept / "manifest.json").read_text())["config_hash"] == old.manifest["config_hash"]
    assert "lr: 0.001 -> 0.002" in new.manifest["extra"]["replaced"]["why"]
    assert [e.id for e in store.entries()] == [key.id]  # the kept copy is not listed as an artifact
    assert store.gc(dry_run=True)[0][0] == kept and kept.is_dir()
    assert [p for p, _ in store.gc()] == [kept] and not kept.exists()
    assert store.verify() == [(key.id, [])]


def test_frozen_run_refuses_replacement_naming_the_stale_keys(tmp_path):
    store = ArtifactStore(tmp_path)
    key = ArtifactKey("reference", 1, "navigate", "bugtrap-particle-dish")
    _write(store, key, {"navigate": {"map": "bugtrap", "seed": 3}})
    store.freeze("reference")
    before = (store.path_of(key) / "manifest.json").read_bytes()
    with pytest.raises(ArtifactError) as exc:
        _write(store, key, {"navigate": {"map": "bugtrap.yaml", "seed": 3}}, payload=b"other")
    msg = str(exc.value)
    assert "frozen run 'reference'" in msg and key.id in msg and "navigate.map" in msg and "--force" in msg
    assert (store.path_of(key) / "manifest.json").read_bytes() == before
    # new artifacts may still be added to a frozen run, and --force replaces (keeping the old one)
    _write(store, ArtifactKey("reference", 1, "collect-rollouts"), {"a": 1})
    forced = _write(store, key, {"navigate": {"map": "x", "seed": 3}}, force=True, payload=b"forced")
    assert (tmp_path / forced.manifest["extra"]["replaced"]["kept_at"] / "manifest.json").read_bytes() == before


def test_nan_policy_is_refused_and_the_good_one_kept(tmp_path):
    store = ArtifactStore(tmp_path)
    key = ArtifactKey("r", 1, "imitate")
    with store.writer(key, {"reward_max": 1.0}) as w:
        torch.save({"w": torch.ones(3), "b": torch.zeros(2)}, w.dir / "latest.pt")
    good = (store.path_of(key) / "latest.pt").read_bytes()
    with pytest.raises(DataError, match=r"latest.pt: 1 of 2 tensors contain NaN.*previous artifact is kept"):
        with store.writer(key, {"reward_max": 2.0}) as w:
            torch.save({"w": torch.full((3,), float("nan")), "b": torch.zeros(2)}, w.dir / "latest.pt")
    assert (store.path_of(key) / "latest.pt").read_bytes() == good
    with pytest.raises(DataError, match="validate says no"):  # the stage's own hook
        def no(_):
            raise DataError("validate says no")
        with store.writer(ArtifactKey("r", 1, "collect-rollouts"), {}, validate=no) as w:
            (w.dir / "x").write_bytes(b"1")
    assert store.find(ArtifactKey("r", 1, "collect-rollouts")) is None


def test_inputs_are_verified_before_use(tmp_path):
    store = ArtifactStore(tmp_path)
    up = _write(store, ArtifactKey("r", 1, "fit-latent", "dish"), {"a": 1}, payload=b"model bytes")
    p = up.path / "payload.bin"
    p.write_bytes(b"model bytez")  # same size, other digest
    with pytest.raises(ArtifactError, match=r"payload.bin: sha256 mismatch"):
        store.get(up.id)
    with pytest.raises(ArtifactError, match=r"payload.bin: sha256 mismatch"):
        _write(store, ArtifactKey("r", 1, "navigate", "m"), {}, inputs=[store.get(up.id, check=False)])
    p.write_bytes(b"model")  # truncated: its own stage is no longer 'up to date'
    assert store.up_to_date(ArtifactKey("r", 1, "fit-latent", "dish"), {"a": 1}, []) is None
    assert store.get(up.id, check=False).id == up.id  # `show` can still inspect it


@pytest.mark.parametrize("damage", ["no_files", "no_keys", "not_json", "files_not_dict", "binary"])
def test_one_malformed_manifest_does_not_break_listing(tmp_path, damage):
    store = ArtifactStore(tmp_path)
    good = _write(store, ArtifactKey("r", 1, "imitate"), {"a": 1})
    bad = _write(store, ArtifactKey("r", 1, "collect-rollouts"), {"a": 1})
    mp = bad.path / "manifest.json"
    m = json.loads(mp.read_text())
    if damage == "no_files":
        del m["files"]
        mp.write_text(json.dumps(m))
    elif damage == "no_keys":
        mp.write_text(json.dumps({"schema_version": 1}))
    elif damage == "not_json":
        mp.write_text("{ truncated")
    elif damage == "files_not_dict":
        m["files"] = ["payload.bin"]
        mp.write_text(json.dumps(m))
    else:
        mp.write_bytes(b"\xff\xfe\x00garbage")
    statuses = {e.id: e.status for e in store.entries()}
    assert statuses == {good.id: "complete", bad.id: "corrupt"}
    results = dict(store.verify())
    assert results[good.id] == [] and results[bad.id] and "manifest" in results[bad.id][0]
    with pytest.raises(ArtifactError, match="manifest"):
        store.get(bad.id)


def test_artifact_root_that_is_a_file(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(ArtifactError, match="is a file, not a folder"):
        ArtifactStore(f)


def test_missing_artifact_names_the_remedy(tmp_path):
    """The remedy is the command the stage declarations registered with the store (the stage runner
    and the CLI load them all)."""
    from stages._common import all_stages

    all_stages()
    store = ArtifactStore(tmp_path)
    _write(store, ArtifactKey("reference", 1, "imitate"), {})
    with pytest.raises(ArtifactError) as exc:
        store.get(ArtifactKey("paper", 1, "imitate"))
    assert "dishctl imitate --run paper --iter 1" in str(exc.value) and "--run reference" in str(exc.value)
    with pytest.raises(ArtifactError, match="dishctl fit-latent --run paper --iter 2 --model sas"):
        store.get(ArtifactKey("paper", 2, "fit-latent", "sas"))


def test_the_store_alone_never_imports_the_stages(tmp_path):
    """Without the declarations registered, a missing artifact's error still names the runs that have
    it, but no command; the library does not reach up into `stages` to find one."""
    code = textwrap.dedent(
        """
        import sys
        from dishctl.errors import ArtifactError
        from dishctl.store import ArtifactKey, ArtifactStore
        store = ArtifactStore(sys.argv[1])
        with store.writer(ArtifactKey("reference", 1, "imitate"), {}) as w:
            (w.dir / "payload.bin").write_bytes(b"abc")
        try:
            store.get(ArtifactKey("paper", 1, "imitate"))
        except ArtifactError as exc:
            print(exc)
        print("stages imported:", any(m == "stages" or m.startswith("stages.") for m in sys.modules))
        """)
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout
    assert "--run reference" in out and "make it with" not in out, out
    assert "stages imported: False" in out, out


# ---------------------------------------------------------------------- two writers, two processes
_WRITER = textwrap.dedent(
    """
    import sys, time
    from dishctl.store import ArtifactStore, ArtifactKey
    from dishctl.errors import DishError
    root, tag, hold, wait = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
    store = ArtifactStore(root, lock_wait_s=wait)
    try:
        with store.writer(ArtifactKey('r', 1, 'fit-latent', 'dish'), {'who': tag}) as w:
            print('locked', flush=True)
            for i in range(20):  # interleaving writers would mix these chunks
                (w.dir / f'chunk{i}.bin').write_bytes(tag.encode() * 1000)
                time.sleep(hold / 20)
    except DishError as exc:
        print('refused:', exc, flush=True)
        sys.exit(2)
    """
)


def _spawn(root, tag, hold=3.0, wait=0.0):
    return subprocess.Popen([sys.executable, "-c", _WRITER, str(root), tag, str(hold), str(wait)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)


def test_two_writer_processes_never_interleave(tmp_path):
    pairs, refused, corrupt = 4, 0, 0
    for k in range(pairs):
        root = tmp_path / f"pair{k}"
        a, b = _spawn(root, f"A{k}"), _spawn(root, f"B{k}")  # started together: either may win
        outs = [p.communicate(timeout=60) for p in (a, b)]
        codes = sorted(p.returncode for p in (a, b))
        assert codes == [0, 2], outs
        loser = next(o for o, p in zip(outs, (a, b)) if p.returncode == 2)[0]
        assert loser.startswith("refused:") and "is being written by another dishctl process (pid" in loser
        assert len([ln for ln in loser.splitlines() if ln.strip()]) == 1
        refused += 1
        store = ArtifactStore(root)
        corrupt += sum(1 for _, problems in store.verify() if problems)
        art = store.get("r/iter-1/fit-latent-dish")
        tags = {(art.path / f"chunk{i}.bin").read_bytes()[:2] for i in range(20)}
        assert len(tags) == 1 and tags == {art.manifest["config"]["who"].encode()}
    assert refused == pairs and corrupt == 0


def test_second_writer_can_wait_for_the_first(tmp_path):
    a = _spawn(tmp_path, "A", hold=1.5)
    assert a.stdout.readline().strip() == "locked"
    b = _spawn(tmp_path, "B", hold=0.1, wait=30)  # waits, then replaces A's (which is kept aside)
    assert a.wait(60) == 0 and b.wait(60) == 0, b.stderr.read()
    store = ArtifactStore(tmp_path)
    art = store.get("r/iter-1/fit-latent-dish")
    assert art.manifest["config"]["who"] == "B"
    kept = tmp_path / art.manifest["extra"]["replaced"]["kept_at"]
    assert json.loads((kept / "manifest.json").read_text())["config"]["who"] == "A"
    assert all(not problems for _, problems in store.verify())


def test_a_replaced_artifact_is_restored_and_the_displaced_one_kept(tmp_path):
    from typer.testing import CliRunner

    from dishctl.cli import app

    store = ArtifactStore(tmp_path)
    key = ArtifactKey("r", 1, "fit-latent", "dish")
    _write(store, key, {"lr": 1e-3}, payload=b"hours of work")
    _write(store, key, {"lr": 2e-3}, payload=b"a mistyped flag")
    res = CliRunner().invoke(app, ["artifacts", "restore", key.id, "--artifacts", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "restored r/iter-1/fit-latent-dish" in res.output
    art = store.get(key.id)
    assert (art.path / "payload.bin").read_bytes() == b"hours of work" and art.manifest["config"] == {"lr": 1e-3}
    # the one it displaced is itself a kept copy (restorable in turn), nothing deleted
    kept = store.kept_copies(key.id)
    assert len(kept) == 1 and (kept[0] / "payload.bin").read_bytes() == b"a mistyped flag"
    store.restore(key.id)
    assert (store.get(key.id).path / "payload.bin").read_bytes() == b"a mistyped flag"
    assert all(not problems for _, problems in store.verify())
    # nothing kept: one line, exit 2
    none = CliRunner().invoke(app, ["artifacts", "restore", "r/iter-1/collect-rollouts", "--artifacts", str(tmp_path)])
    assert none.exit_code == 2 and "no replaced copy kept" in none.output


@pytest.mark.parametrize("cmd", [["ls"], ["verify"], ["gc"], ["restore", "r/iter-1/x"]])
def test_a_missing_artifact_root_is_an_error_not_an_empty_store(tmp_path, cmd):
    from typer.testing import CliRunner

    from dishctl.cli import app

    res = CliRunner().invoke(app, ["artifacts", *cmd, "--artifacts", str(tmp_path / "typo")])
    assert res.exit_code == 2 and "no such folder" in res.output
    assert len([ln for ln in res.output.splitlines() if ln.strip()]) == 1, res.output


def test_the_frozen_note_names_the_command_that_unfreezes(tmp_path):
    store = ArtifactStore(tmp_path)
    _write(store, ArtifactKey("x", 1, "imitate"), {"a": 1})
    store.freeze("x")
    assert "`dishctl artifacts freeze x --undo`" in (tmp_path / "x" / "FROZEN").read_text()


def test_a_writer_that_waited_reuses_what_the_first_made(tmp_path):
    """Two identical stage runs at once with DISHCTL_LOCK_WAIT_S: the second waits for the lock,
    then finds the artifact made and up to date, and reuses it (no error, nothing redone)."""
    import threading

    from dishctl.config import RunConfig
    from stages._common import Prepared, Stage, run_stage

    calls = []

    def body(ctx, w):
        calls.append(1)
        entered.set()
        import time

        time.sleep(1.0)
        (w.dir / "out.txt").write_text("made once")
        return ["made"]

    entered = threading.Event()
    stage = Stage(name="toy-wait", summary="toy", key=lambda cfg, l, o: ArtifactKey(cfg.run, l, "toy-wait"),
                  inputs=lambda cfg, l, o: [], prepare=lambda ctx: Prepared({"x": 1}, []), body=body,
                  seed_name=lambda o: "toy-wait")
    cfg = RunConfig(run="t", artifact_root=str(tmp_path))
    results = {}

    def go(name, wait):
        results[name] = run_stage(stage, cfg, ArtifactStore(tmp_path, lock_wait_s=wait))

    a = threading.Thread(target=go, args=("a", 0.0))
    a.start()
    assert entered.wait(10)
    go("b", 30.0)  # blocks on the lock until a finishes
    a.join(30)
    assert calls == [1]
    assert not results["a"].up_to_date and results["b"].up_to_date
    assert results["b"].artifact.id == "t/iter-1/toy-wait"


def test_a_map_is_hashed_by_what_it_resolves_to_not_the_string_typed(tmp_path):
    """`--map bugtrap`, `--map bugtrap.yaml` and the file's path are one navigate config (the same
    hash, so the shipped artifact stays up to date); a map file with other content is another."""
    from dishctl.config import load_run_config
    from dishctl.configio import config_hash
    from stages import navigate
    from stages._common import make_ctx, prepare

    # the shipped artifact's command: --run reference --map bugtrap --set navigate.episodes=10
    cfg = load_run_config(REPO / "configs" / "humanoid.yaml", ["run=reference", "navigate.episodes=10"])
    store = ArtifactStore(REPO / "artifacts")

    def hashed(map_name):
        opts = {"map_name": map_name, "planner": "particle", "model": "dish", "video": None, "policy": None}
        ctx = make_ctx(navigate.STAGE, cfg, store, 1, opts)
        return config_hash(prepare(ctx).config)

    src = REPO / "configs" / "maps" / "bugtrap.yaml"
    shipped = hashed("bugtrap")
    assert hashed("bugtrap.yaml") == hashed(str(src)) == shipped
    other = tmp_path / "bugtrap.yaml"
    other.write_text(src.read_text().replace("goal: {x: 6.0,", "goal: {x: 6.5,", 1))
    assert hashed(str(other)) != shipped
