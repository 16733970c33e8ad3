"""The registries: each name defined once and read by configs, loaders and the CLI."""

import pytest

from dishctl.config import RunConfig
from dishctl.configio import load_config, override
from dishctl.errors import ConfigError
from dishctl.registry import MODELS, PLANNERS, TASKS, parse_policy, task_index


def test_every_model_entry_loads_the_class_of_that_kind_and_control():
    for e in MODELS:
        cls = MODELS.load(e.name)
        assert cls.kind == e.name and cls.control == e.facts["control"]


def test_configs_accept_the_registered_names_and_name_the_choices_otherwise():
    cfg = RunConfig()
    assert cfg.evaluate.models == MODELS.names() and cfg.evaluate.tasks == TASKS.names()
    with pytest.raises(ConfigError, match="navigate.model': unknown internal model 'xyz': expected dish, sas, shs or zaz"):
        load_config(RunConfig, None, ["navigate.model=xyz"])
    # the planner inside imitate searches h: only command-searching models
    with pytest.raises(ConfigError, match="expected dish or shs"):
        load_config(RunConfig, None, ["command_planner.model=sas"])
    assert PLANNERS.canonical("pf") == "particle" and task_index("right") == 2


def test_override_always_validates_again():
    nav = RunConfig().navigate
    assert override(nav, {"model": "shs", "planner.device": "cpu", "seed": None}).model == "shs"
    with pytest.raises(ConfigError, match="model"):
        override(nav, {"model": "nope"})
    with pytest.raises(ConfigError, match="n_particles"):
        override(nav, {"planner.n_particles": 0})


def test_policy_references_name_their_source(tmp_path):
    ckpt = tmp_path / "latest.pt"
    ckpt.write_bytes(b"")
    assert parse_policy("deepmimic:humanoid3d_walk").source == "deepmimic"
    assert parse_policy(str(ckpt)).source == "checkpoint"
    assert parse_policy("run/iter-1/imitate").source == "artifact"
    assert parse_policy(str(ckpt), allow=("deepmimic", "artifact")).source == "artifact"
