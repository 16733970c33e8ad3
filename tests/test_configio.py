"""Config loading: YAML errors, unknown keys, out-of-range values, overrides, hashing."""

from __future__ import annotations

import pytest
from pydantic import Field

from dishctl._base import StrictModel
from dishctl.configio import apply_overrides, config_hash, load_config
from dishctl.errors import ConfigError


class Inner(StrictModel):
    batch_size: int = Field(4096, gt=0)
    lr: float = 1e-3


class Outer(StrictModel):
    seed: int = 0
    ppo: Inner = Inner()


def test_defaults_and_overrides(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("ppo:\n  lr: 0.5\n")
    cfg = load_config(Outer, p, ["ppo.batch_size=1024", "seed=3"])
    assert cfg.ppo.batch_size == 1024 and cfg.ppo.lr == 0.5 and cfg.seed == 3


@pytest.mark.parametrize(
    "text, overrides, match",
    [
        ("ppo:\n  batch_size: -5\n", [], r"c.yaml: field 'ppo.batch_size': Input should be greater than 0"),
        ("ppo:\n  bogus: 1\n", [], r"c.yaml: field 'ppo.bogus': unknown field"),
        ("ppo: [1, 2\n", [], r"c.yaml \(line \d+, column \d+\): malformed YAML"),
        ("- 1\n- 2\n", [], r"top level must be a mapping"),
        ("{}\n", ["ppo.batch_size=0"], r"field 'ppo.batch_size'"),
        ("{}\n", ["nokey"], r"expected dotted.key=value"),
    ],
)
def test_bad_input_one_clear_line(tmp_path, text, overrides, match):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match) as exc:
        load_config(Outer, p, overrides)
    assert "\n" not in str(exc.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(Outer, tmp_path / "missing.yaml")


def test_yaml_never_runs_code(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("seed: !!python/object/apply:os.system ['echo pwned']\n")
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_config(Outer, p)


def test_hash_changes_with_any_field():
    a, b = Outer(), Outer(ppo=Inner(lr=2e-3))
    assert config_hash(a) == config_hash(Outer()) != config_hash(b)


def test_apply_overrides_nested_copy():
    base = {"a": {"b": 1}}
    new = apply_overrides(base, ["a.c=[1, 2]"])
    assert new == {"a": {"b": 1, "c": [1, 2]}} and base == {"a": {"b": 1}}


def test_a_nested_section_keeps_the_fields_own_defaults(tmp_path):
    # NavigateConfig gives its planner a temperature and a command bound of its own; a YAML that
    # sets only the particle count must keep them (not fall back to PlannerConfig's class defaults)
    from dishctl.config import RunConfig
    from dishctl.planning.config import NavigateConfig, PlannerConfig

    own = NavigateConfig().planner
    assert own.temperature != PlannerConfig().temperature and own.u_bound != PlannerConfig().u_bound
    p = tmp_path / "c.yaml"
    p.write_text("navigate:\n  planner: {n_particles: 64}\n")
    nav = load_config(RunConfig, p).navigate
    assert nav.planner.n_particles == 64
    assert nav.planner.temperature == own.temperature and nav.planner.u_bound == own.u_bound
    p.write_text("navigate:\n  planner: {n_particles: 64, temperature: 3.0}\n")
    assert load_config(RunConfig, p).navigate.planner.temperature == 3.0  # what the file says wins
