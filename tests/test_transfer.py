"""`dishctl artifacts export / import`: a run moved whole, and every bad archive refused with nothing written."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dishctl.errors import ArtifactError
from dishctl.store import ArtifactKey, ArtifactStore
from dishctl.transfer import INDEX, export_run, import_archive

runner = CliRunner()


def _run(root: Path) -> ArtifactStore:
    """A run 'r' of two artifacts, the second reading the first, plus a partial and a replaced copy."""
    store = ArtifactStore(root)
    a = ArtifactKey("r", 1, "imitate")
    b = ArtifactKey("r", 1, "fit-latent", "dish")
    with store.writer(a, {"v": 1}, seed=1) as w:
        (w.dir / "model.pt").write_bytes(b"weights" * 100)
    first = w.artifact
    with store.writer(b, {"v": 1}, [first], seed=1) as w:
        (w.dir / "sub").mkdir()
        (w.dir / "sub" / "log.csv").write_bytes(b"epoch,loss\n1,2\n")
    with store.writer(b, {"v": 2}, [first], seed=1) as w:  # the v=1 one goes to .replaced/
        (w.dir / "sub").mkdir()
        (w.dir / "sub" / "log.csv").write_bytes(b"epoch,loss\n1,1\n")
    (root / "r" / "iter-2" / ".partial-imitate").mkdir(parents=True)
    store.freeze("r")
    return store


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
            and ".locks" not in p.parts}


def _members(archive: Path) -> list[tuple[tarfile.TarInfo, bytes]]:
    with tarfile.open(archive) as tar:
        return [(m, tar.extractfile(m).read()) for m in tar]  # type: ignore[union-attr]


def _rewrite(archive: Path, dest: Path, members: list[tuple[tarfile.TarInfo, bytes]]) -> Path:
    with tarfile.open(dest, "w") as tar:
        for m, data in members:
            m.size = len(data)
            tar.addfile(m, io.BytesIO(data) if m.isreg() else None)
    return dest


@pytest.fixture
def exported(tmp_path):
    src = _run(tmp_path / "src")
    res = export_run(src, "r", tmp_path / "r.tar")
    assert sorted(res.artifacts) == ["r/iter-1/fit-latent-dish", "r/iter-1/imitate"]
    return src, tmp_path / "r.tar"


def test_export_import_round_trip_verifies_and_keeps_frozen(tmp_path, exported):
    src, archive = exported
    names = [m.name for m, _ in _members(archive)]
    assert names[0] == INDEX and not any(".partial" in n or ".replaced" in n for n in names)
    dest = ArtifactStore(tmp_path / "dest")
    res = import_archive(dest, archive)
    assert sorted(res.artifacts) == ["r/iter-1/fit-latent-dish", "r/iter-1/imitate"] and res.present == []
    assert dest.verify() == [("r/iter-1/fit-latent-dish", []), ("r/iter-1/imitate", [])]
    assert dest.is_frozen("r")
    for aid in res.artifacts:
        assert dest.get(aid).digest == src.get(aid).digest
    again = import_archive(dest, archive)  # the same content already there: nothing to do
    assert again.artifacts == [] and len(again.present) == 2
    assert not [p for p in (tmp_path / "dest").iterdir() if p.name.startswith(".import-")]


def _refused(tmp_path: Path, archive: Path, match: str) -> None:
    root = tmp_path / "dest"
    dest = ArtifactStore(root)
    with pytest.raises(ArtifactError, match=match):
        import_archive(dest, archive)
    assert not root.exists(), "a refused import must leave nothing behind"


def test_tampered_payload_is_refused_and_nothing_written(tmp_path, exported):
    _, archive = exported
    ms = _members(archive)
    i = next(k for k, (m, _) in enumerate(ms) if m.name.endswith("model.pt"))
    ms[i] = (ms[i][0], b"X" + ms[i][1][1:])
    _refused(tmp_path, _rewrite(archive, tmp_path / "t.tar", ms), "model.pt: sha256 differs from its manifest")


def test_tampered_manifest_is_refused_by_the_index(tmp_path, exported):
    _, archive = exported
    ms = _members(archive)
    i = next(k for k, (m, _) in enumerate(ms) if m.name == "r/iter-1/imitate/manifest.json")
    manifest = json.loads(ms[i][1])
    manifest["metrics"] = {"return": 1e9}
    ms[i] = (ms[i][0], json.dumps(manifest).encode())
    _refused(tmp_path, _rewrite(archive, tmp_path / "t.tar", ms), "manifest of r/iter-1/imitate: sha256 differs")


@pytest.mark.parametrize("where", ["middle", "last file", "last header"])
def test_truncated_archive_is_refused(tmp_path, exported, where):
    _, archive = exported
    data = archive.read_bytes()
    with tarfile.open(archive) as tar:
        last = tar.getmembers()[-1]
    cut = {"middle": len(data) // 2, "last file": last.offset_data + last.size // 2, "last header": last.offset}[where]
    short = tmp_path / "short.tar"
    short.write_bytes(data[:cut])
    _refused(tmp_path, short, "truncated|missing from the archive|has no manifest")


def test_truncated_gzip_archive_is_refused(tmp_path):
    src = _run(tmp_path / "src")
    gz = tmp_path / "r.tar.gz"
    export_run(src, "r", gz)
    short = tmp_path / "short.tar.gz"
    short.write_bytes(gz.read_bytes()[:-40])
    _refused(tmp_path, short, "truncated")


def test_member_leaving_the_root_or_a_link_is_refused(tmp_path, exported):
    _, archive = exported
    ms = _members(archive)
    evil = tarfile.TarInfo("r/iter-1/imitate/../../../../escaped")
    _refused(tmp_path, _rewrite(archive, tmp_path / "up.tar", ms[:1] + [(evil, b"x")] + ms[1:]), "would leave the artifact root")
    absolute = tarfile.TarInfo("/tmp/escaped")
    _refused(tmp_path, _rewrite(archive, tmp_path / "abs.tar", ms[:1] + [(absolute, b"x")] + ms[1:]),
             "would leave the artifact root")
    link = tarfile.TarInfo("r/iter-1/imitate/model.pt")
    link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
    others = [(m, d) for m, d in ms if m.name != "r/iter-1/imitate/model.pt"]
    _refused(tmp_path, _rewrite(archive, tmp_path / "link.tar", others[:2] + [(link, b"")] + others[2:]), "is a link")
    extra = tarfile.TarInfo("r/iter-1/imitate/extra.sh")
    _refused(tmp_path, _rewrite(archive, tmp_path / "extra.tar", ms + [(extra, b"#!/bin/sh")]),
             "not a file its manifest lists")
    assert not (tmp_path / "escaped").exists() and not Path("/tmp/escaped").exists()


def test_index_naming_a_run_outside_the_root_is_refused(tmp_path, exported):
    _, archive = exported
    ms = _members(archive)
    index = json.loads(ms[0][1])
    index["run"] = ".."
    ms[0] = (ms[0][0], json.dumps(index).encode())
    _refused(tmp_path, _rewrite(archive, tmp_path / "run.tar", ms), "is not a run name")


def test_a_manifest_listing_a_file_outside_its_folder_is_refused(tmp_path, exported):
    _, archive = exported
    ms = _members(archive)
    i = next(k for k, (m, _) in enumerate(ms) if m.name == "r/iter-1/imitate/manifest.json")
    manifest = json.loads(ms[i][1])
    manifest["files"]["../../evil"] = {"sha256": "0" * 64, "bytes": 1}
    data = json.dumps(manifest).encode()
    ms[i] = (ms[i][0], data)
    index = json.loads(ms[0][1])  # an index made to agree with the edited manifest
    for a in index["artifacts"]:
        if a["id"] == "r/iter-1/imitate":
            a["manifest_sha256"] = hashlib.sha256(data).hexdigest()
    ms[0] = (ms[0][0], json.dumps(index).encode())
    _refused(tmp_path, _rewrite(archive, tmp_path / "m.tar", ms), "outside its folder")


def test_other_content_under_the_same_id_refuses_the_whole_import(tmp_path, exported):
    _, archive = exported
    dest = ArtifactStore(tmp_path / "dest")
    with dest.writer(ArtifactKey("r", 1, "imitate"), {"v": 99}, seed=1) as w:
        (w.dir / "model.pt").write_bytes(b"other")
    before = _tree(tmp_path / "dest")
    with pytest.raises(ArtifactError, match="already under .* with other content"):
        import_archive(dest, archive)
    assert _tree(tmp_path / "dest") == before


def test_cli_export_import_and_a_tampered_archive_in_one_line(tmp_path):
    from dishctl.cli import app

    _run(tmp_path / "src")
    archive = tmp_path / "r.tar.gz"
    res = runner.invoke(app, ["artifacts", "export", "r", "-o", str(archive), "--artifacts", str(tmp_path / "src")])
    assert res.exit_code == 0 and "exported run 'r': 2 artifacts" in res.output, res.output
    res = runner.invoke(app, ["artifacts", "import", str(archive), "--artifacts", str(tmp_path / "dest")])
    assert res.exit_code == 0 and "imported run 'r'" in res.output and "2 artifacts" in res.output, res.output
    ms = []
    with tarfile.open(archive) as tar:
        for m in tar:
            data = tar.extractfile(m).read()  # type: ignore[union-attr]
            ms.append((m, data[:-1] + b"!" if m.name.endswith("log.csv") else data))
    bad = _rewrite(archive, tmp_path / "bad.tar", ms)
    res = runner.invoke(app, ["artifacts", "import", str(bad), "--artifacts", str(tmp_path / "other")])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 2 and len(lines) == 1 and "sha256 differs" in lines[0], res.output
    assert not (tmp_path / "other").exists()
    res = runner.invoke(app, ["artifacts", "export", "nope", "-o", str(archive), "--artifacts", str(tmp_path / "src")])
    assert res.exit_code == 2 and "run 'nope' not found" in res.output
