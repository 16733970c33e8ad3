"""The artifact store: atomic writes, up-to-date checks, corruption detection, safe loading."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from dishctl.errors import ArtifactError, SchemaError
from dishctl.store import ArtifactKey, ArtifactStore, check_h5_schema, load_torch


def _write(store: ArtifactStore, key: ArtifactKey, cfg: dict, inputs=(), force=False, payload=b"abc"):
    with store.writer(key, cfg, list(inputs), seed=1, force=force) as w:
        (w.dir / "payload.bin").write_bytes(payload)
        w.metrics["x"] = 1.5
    return w.artifact


def test_write_then_up_to_date_and_config_change(tmp_path):
    store = ArtifactStore(tmp_path)
    key = ArtifactKey("r", 1, "collect-rollouts")
    art = _write(store, key, {"a": 1})
    assert (art.path / "manifest.json").is_file()
    m = art.manifest
    assert m["stage"] == "collect-rollouts" and m["seed"] == 1 and m["metrics"] == {"x": 1.5}
    assert m["files"]["payload.bin"]["bytes"] == 3
    assert store.up_to_date(key, {"a": 1}, []) is not None
    assert store.up_to_date(key, {"a": 2}, []) is None  # a changed field makes it run again
    with pytest.raises(ArtifactError, match="up to date; pass --force"):
        _write(store, key, {"a": 1})  # the same config and inputs are never redone silently
    art2 = _write(store, key, {"a": 2}, payload=b"new")  # a stale artifact is rebuilt and replaced
    assert (art2.path / "payload.bin").read_bytes() == b"new"
    assert art2.manifest["extra"]["replaced_config_hash"] == art.manifest["config_hash"]
    assert store.up_to_date(key, {"a": 2}, []) is not None
    art3 = _write(store, key, {"a": 2}, force=True, payload=b"forced")
    assert (art3.path / "payload.bin").read_bytes() == b"forced"


def test_inputs_change_invalidates(tmp_path):
    store = ArtifactStore(tmp_path)
    up = _write(store, ArtifactKey("r", 1, "imitate"), {"p": 1})
    key = ArtifactKey("r", 1, "collect-rollouts")
    _write(store, key, {"a": 1}, inputs=[up])
    assert store.up_to_date(key, {"a": 1}, [up]) is not None
    up2 = _write(store, ArtifactKey("r", 1, "imitate"), {"p": 1}, force=True, payload=b"other")
    assert store.up_to_date(key, {"a": 1}, [up2]) is None
    assert store.get(key).manifest["inputs"][0]["id"] == "r/iter-1/imitate"


def test_interrupted_write_is_not_complete(tmp_path):
    store = ArtifactStore(tmp_path)
    key = ArtifactKey("r", 1, "imitate")
    with pytest.raises(RuntimeError):
        with store.writer(key, {"a": 1}) as w:
            (w.dir / "ckpt.pt").write_bytes(b"half")
            raise RuntimeError("killed")
    statuses = {aid: s for aid, s, _ in store.list()}
    assert statuses == {"r/iter-1/imitate": "partial"}
    with pytest.raises(ArtifactError, match="unfinished"):
        store.get(key)
    # The partial folder survives so the next attempt can resume from it.
    with store.writer(key, {"a": 1}) as w:
        assert (w.dir / "ckpt.pt").read_bytes() == b"half"
    assert store.get(key).manifest["files"]["ckpt.pt"]["bytes"] == 4


def test_partial_with_other_config_starts_clean(tmp_path):
    store = ArtifactStore(tmp_path)
    key = ArtifactKey("r", 1, "imitate")
    with pytest.raises(RuntimeError):
        with store.writer(key, {"a": 1}) as w:
            (w.dir / "ckpt.pt").write_bytes(b"half")
            raise RuntimeError
    with store.writer(key, {"a": 2}) as w:
        assert not (w.dir / "ckpt.pt").exists()


def test_killed_process_leaves_no_complete_artifact(tmp_path):
    """SIGKILL in the middle of a stage write: `ls` must not report it as done."""
    script = textwrap.dedent(
        f"""
        import time
        from dishctl.store import ArtifactStore, ArtifactKey
        store = ArtifactStore({str(tmp_path)!r})
        with store.writer(ArtifactKey('r', 1, 'fit-latent', 'dish'), {{'a': 1}}) as w:
            (w.dir / 'model.pt').write_bytes(b'x' * 1000)
            print('writing', flush=True)
            time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parent.parent)
    assert proc.stdout.readline().strip() == "writing"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    listed = ArtifactStore(tmp_path).list()
    assert [(a, s) for a, s, _ in listed] == [("r/iter-1/fit-latent-dish", "partial")]


def test_verify_detects_flipped_byte(tmp_path):
    store = ArtifactStore(tmp_path)
    art = _write(store, ArtifactKey("r", 1, "imitate"), {"a": 1}, payload=bytes(range(200)))
    assert store.verify() == [(art.id, [])]
    p = art.path / "payload.bin"
    data = bytearray(p.read_bytes())
    data[17] ^= 0x01
    p.write_bytes(bytes(data))
    [(aid, problems)] = store.verify()
    assert aid == art.id and problems and "sha256" in problems[0]


def test_get_errors(tmp_path):
    store = ArtifactStore(tmp_path)
    with pytest.raises(ArtifactError, match="not found"):
        store.get("nope/iter-1/imitate")
    _write(store, ArtifactKey("r", 1, "imitate"), {})
    with pytest.raises(ArtifactError, match="expected 'fit-latent'"):
        store.get("r/iter-1/imitate", stage="fit-latent")
    with pytest.raises(ArtifactError):
        store.get("../etc")


def test_newer_manifest_schema_rejected(tmp_path):
    store = ArtifactStore(tmp_path)
    art = _write(store, ArtifactKey("r", 1, "imitate"), {})
    m = json.loads((art.path / "manifest.json").read_text())
    m["schema_version"] = 99
    (art.path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(SchemaError, match="99"):
        store.get(art.id)


def test_load_torch_refuses_pickled_code(tmp_path):
    good = tmp_path / "good.pt"
    torch.save({"w": torch.ones(2), "n": 3, "cfg": {"a": [1, 2]}}, good)
    assert load_torch(good)["n"] == 3

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    bad = tmp_path / "bad.pt"
    torch.save({"x": Evil()}, bad)
    with pytest.raises(ArtifactError, match="refused"):
        load_torch(bad)


def test_h5_schema_check(tmp_path):
    p = tmp_path / "f.h5"
    with h5py.File(p, "w") as f:
        f.attrs["schema_version"] = 7
        f.attrs["kind"] = "rollouts"
        f["x"] = np.zeros(3)
    with h5py.File(p, "r") as f:
        with pytest.raises(SchemaError, match="newer"):
            check_h5_schema(f, "rollouts", 1, str(p))
        with pytest.raises(SchemaError, match="expected 'model'"):
            check_h5_schema(f, "model", 9, str(p))
        assert check_h5_schema(f, "rollouts", 7, str(p)) == 7


def test_report_lineage_finds_an_input_of_another_run(tmp_path):
    """A warm start from another run (e.g. `fresh-nd1/...` feeding `reference/...`) is current in
    the report's lineage while it is there, and 'no longer present' once it is gone."""
    from dishctl.report import Report

    store = ArtifactStore(tmp_path)
    with store.writer(ArtifactKey(run="other", iteration=1, stage="fit-latent", variant="dish"), {"a": 1}) as w:
        (w.dir / "model.pt").write_bytes(b"w")
    src = store.get("other/iter-1/fit-latent-dish")
    with store.writer(ArtifactKey(run="main", iteration=1, stage="fit-latent", variant="dish"), {"a": 2}, [src]) as w:
        (w.dir / "model.pt").write_bytes(b"v")
    art = store.get("main/iter-1/fit-latent-dish")
    assert Report(store, "main").stale_inputs(art) == []
    shutil.rmtree(src.path)
    assert Report(store, "main").stale_inputs(art) == ["other/iter-1/fit-latent-dish (no longer present)"]


def test_report_lineage_does_not_call_a_fit_continued_from_itself_stale(tmp_path):
    """A fit warm-started from its own earlier version (`--init <its own id> --force`) replaces that version:
    the lineage names it as its own earlier version, not as a stale input; any other changed input still is."""
    from dishctl.report import Report
    from dishctl.report.lineage import lineage_section

    store = ArtifactStore(tmp_path)
    key = ArtifactKey(run="main", iteration=1, stage="fit-latent", variant="dish")
    with store.writer(ArtifactKey(run="main", iteration=1, stage="collect-rollouts"), {"r": 1}) as w:
        (w.dir / "rollouts.h5").write_bytes(b"r")
    data = store.get("main/iter-1/collect-rollouts")
    with store.writer(key, {"a": 1}, [data]) as w:
        (w.dir / "model.pt").write_bytes(b"first part")
    first = store.get(key.id)
    with store.writer(key, {"a": 2}, [data, first], force=True) as w:
        (w.dir / "model.pt").write_bytes(b"second part")
    art = store.get(key.id)
    assert art.digest != first.digest
    rep = Report(store, "main")
    assert rep.stale_inputs(art) == []
    rep.used[key.id] = art
    row = next(ln for ln in lineage_section(rep) if ln.startswith(f"| `{key.id}`"))
    assert f"{key.id} ({first.digest[:12]}, its own earlier version)" in row and row.rstrip(" |").endswith("current")
    with store.writer(ArtifactKey(run="main", iteration=1, stage="collect-rollouts"), {"r": 2}, force=True) as w:
        (w.dir / "rollouts.h5").write_bytes(b"new data")
    assert Report(store, "main").stale_inputs(art) == [
        f"main/iter-1/collect-rollouts (made from {data.digest[:12]}, now {store.get(data.id).digest[:12]})"]
