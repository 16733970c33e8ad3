"""The CLI surface: one clear line and a non-zero exit for bad input; artifacts commands."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from dishctl.cli import app
from dishctl.store import ArtifactKey, ArtifactStore

REPO = Path(__file__).resolve().parent.parent
runner = CliRunner()


def _err_lines(result) -> list[str]:
    text = result.stderr if result.stderr else result.output
    return [ln for ln in text.splitlines() if ln.strip()]


@pytest.mark.parametrize(
    "yaml_text, extra, needle",
    [
        (None, [], "config file not found"),
        ("env: [1, 2\n", [], "malformed YAML"),
        ("imitate:\n  bogus_field: 1\n", [], "field 'imitate.bogus_field': unknown field"),
        ("imitate:\n  ppo:\n    batch_size: -4096\n", [], "field 'imitate.ppo.batch_size'"),
        ("{}\n", ["--set", "imitate.ppo.batch_size=-1"], "field 'imitate.ppo.batch_size'"),
        ("{}\n", ["--set", "no_such_section.x=1"], "unknown field"),
    ],
)
def test_bad_config_one_line(tmp_path, yaml_text, extra, needle):
    cfg = tmp_path / "bad.yaml"
    if yaml_text is not None:
        cfg.write_text(yaml_text)
    result = runner.invoke(app, ["collect-rollouts", "--config", str(cfg), "--artifacts", str(tmp_path / "a"), *extra])
    assert result.exit_code == 2, result.output
    lines = _err_lines(result)
    assert len(lines) == 1 and needle in lines[0], lines
    assert "Traceback" not in result.output


def test_every_stage_has_help():
    for cmd in ("imitate", "collect-rollouts", "fit-latent", "evaluate", "navigate", "pipeline", "play"):
        result = runner.invoke(app, [cmd, "--help"])
        assert result.exit_code == 0 and "--help" in result.output
    for flag in ("--config", "--run", "--iter", "--seed"):
        assert flag in runner.invoke(app, ["fit-latent", "--help"]).output
    assert "--map" in runner.invoke(app, ["navigate", "--help"]).output


def test_artifacts_commands(tmp_path):
    store = ArtifactStore(tmp_path)
    with store.writer(ArtifactKey("r", 1, "imitate"), {"a": 1}, seed=3) as w:
        (w.dir / "latest.pt").write_bytes(b"0123456789")
        w.metrics["return_t0"] = 12.5
    with pytest.raises(RuntimeError):
        with store.writer(ArtifactKey("r", 1, "collect-rollouts"), {"a": 1}) as w:
            raise RuntimeError

    ls = runner.invoke(app, ["artifacts", "ls", "--artifacts", str(tmp_path)])
    assert ls.exit_code == 0
    assert "r/iter-1/imitate" in ls.output and "complete" in ls.output and "partial" in ls.output

    show = runner.invoke(app, ["artifacts", "show", "r/iter-1/imitate", "--artifacts", str(tmp_path)])
    assert show.exit_code == 0 and "return_t0" in show.output and "latest.pt" in show.output

    missing = runner.invoke(app, ["artifacts", "show", "r/iter-9/imitate", "--artifacts", str(tmp_path)])
    assert missing.exit_code == 2 and "not found" in missing.output

    ok = runner.invoke(app, ["artifacts", "verify", "--artifacts", str(tmp_path)])
    assert ok.exit_code == 0 and "0 corrupt" in ok.output
    p = tmp_path / "r/iter-1/imitate/latest.pt"
    b = bytearray(p.read_bytes())
    b[3] ^= 0xFF
    p.write_bytes(bytes(b))
    bad = runner.invoke(app, ["artifacts", "verify", "--artifacts", str(tmp_path)])
    assert bad.exit_code == 1 and "sha256 mismatch" in bad.output


def test_shipped_configs_load():
    from dishctl.config import load_run_config

    paper = load_run_config(REPO / "configs" / "humanoid.yaml")
    assert paper.fit_latent.apiae.n_z == 3 and paper.imitate.ppo.batch_size == 4096
    smoke = load_run_config(REPO / "configs" / "smoke.yaml")
    assert smoke.run == "smoke"
