"""The names dishctl knows, each defined once: internal models, planners, policy sources, tasks.

A `Registry` is a list of named entries (LeRobot's pattern): config validation
(`Annotated[str, MODELS.validator()]`), the CLI's help texts (`MODELS.help()`) and the loaders
(`MODELS.load(name)`, which imports the entry's `target` on demand, so this module imports nothing
heavy and no subpackage imports another through it) all read the same list.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from pydantic import AfterValidator

from dishctl.errors import ConfigError


@dataclass(frozen=True)
class Entry:
    """One name: what it is, where its implementation lives ('package.module:attr'), its aliases,
    and any facts the callers need without loading it (e.g. a model's control: 'h' or 'a')."""

    name: str
    summary: str
    target: str = ""
    aliases: tuple[str, ...] = ()
    facts: dict[str, Any] = field(default_factory=dict)


class Registry:
    """Named entries of one kind (`what`: 'internal model', 'planner', ...)."""

    def __init__(self, what: str, entries: list[Entry]):
        self.what = what
        self._entries = {e.name: e for e in entries}
        self._alias = {a: e.name for e in entries for a in (e.name, *e.aliases)}

    def __iter__(self) -> Iterator[Entry]:
        return iter(self._entries.values())

    def __contains__(self, name: object) -> bool:
        return name in self._alias

    def names(self, **facts: Any) -> list[str]:
        """The canonical names, optionally only those whose facts match (`control="h"`)."""
        return [e.name for e in self if all(e.facts.get(k) == v for k, v in facts.items())]

    def canonical(self, name: str, **facts: Any) -> str:
        """The canonical name of `name` or an alias; `ConfigError` listing the choices otherwise."""
        choices = self.names(**facts)
        canon = self._alias.get(name)
        if canon is None or canon not in choices:
            raise ConfigError(f"unknown {self.what} {name!r}: expected {self.choices(**facts)}")
        return canon

    def __getitem__(self, name: str) -> Entry:
        return self._entries[self.canonical(name)]

    def choices(self, **facts: Any) -> str:
        """'dish, sas, shs or zaz'."""
        names = self.names(**facts)
        return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]

    def help(self, **facts: Any) -> str:
        """'dish (APIAE latent SDE), sas (...), ...' for a CLI option's help."""
        return "; ".join(f"{e.name} ({e.summary})" for e in self if e.name in self.names(**facts))

    def validator(self, **facts: Any) -> AfterValidator:
        """A pydantic validator accepting the (canonical) names, e.g. `Annotated[str, MODELS.validator()]`."""

        def check(value: str) -> str:
            if value not in self.names(**facts):
                raise ValueError(f"unknown {self.what} {value!r}: expected {self.choices(**facts)}")
            return value

        return AfterValidator(check)

    def load(self, name: str) -> Any:
        """The implementation `target` of an entry, imported now."""
        entry = self[name]
        module, _, attr = entry.target.partition(":")
        return getattr(importlib.import_module(module), attr)


# Internal models (paper Sec. 3.2 and the ablation baselines of App. "Training internal models").
# control: what the planner searches, the command h or the 36-D action a.
DISH, SAS, SHS, ZAZ = "dish", "sas", "shs", "zaz"
MODELS = Registry("internal model", [
    Entry(DISH, "APIAE latent SDE", "dishctl.latent.apiae:DishModel", facts={"control": "h", "display": "DISH"}),
    Entry(SAS, "baseline: state-action-state", "dishctl.latent.baselines:SASModel",
          facts={"control": "a", "display": "sas'"}),
    Entry(SHS, "baseline: state-command-state", "dishctl.latent.baselines:SHSModel",
          facts={"control": "h", "display": "shs'"}),
    Entry(ZAZ, "baseline: VAE latent + latent dynamics on actions", "dishctl.latent.baselines:ZAZModel",
          facts={"control": "a", "display": "zaz'"}),
])

# Planners of `navigate --planner`: how a `PlannerConfig` is turned into the planner that runs.
PARTICLE, GREEDY = "particle", "greedy"
PLANNERS = Registry("planner", [
    Entry(PARTICLE, "Algorithm 1 with the full horizon", "dishctl.planning.navigate:particle_planner",
          aliases=("pf",)),
    Entry(GREEDY, "one-step horizon, the no-planning baseline", "dishctl.planning.navigate:greedy_planner"),
])

# The trajectory-following tasks t (one-hot index into the env's clips: left, straight, right).
TASKS = Registry("task", [
    Entry("left", "turn left (walker/turn_left1)", facts={"index": 0}),
    Entry("straight", "walk straight (walker/0walk_forward)", facts={"index": 1}),
    Entry("right", "turn right (walker/turn_right1)", facts={"index": 2}),
])


def task_index(name: str) -> int:
    return int(TASKS[name].facts["index"])


# ---------------------------------------------------------------------- policy sources

@dataclass(frozen=True)
class PolicyRef:
    """A parsed policy reference: `source` is one of `POLICY_SOURCES`, `ref` what it names."""

    source: str
    ref: str

    @property
    def text(self) -> str:
        return self.ref


DEEPMIMIC_PREFIX = "deepmimic:"


def _is_deepmimic(text: str) -> bool:
    return text.startswith(DEEPMIMIC_PREFIX)


def _is_checkpoint(text: str) -> bool:
    return Path(text).exists()


POLICY_SOURCES = Registry("policy source", [
    Entry("deepmimic", "'deepmimic:<name>': a DeepMimic policy of pybullet_data, converted on the fly (ignores h)",
          "dishctl.rl.playback:deepmimic_policy", facts={"matches": _is_deepmimic}),
    Entry("checkpoint", "an imitate checkpoint file (latest.pt) or a folder holding one", "dishctl.rl.playback:checkpoint_policy",
          facts={"matches": _is_checkpoint}),
    Entry("artifact", "an imitate artifact id <run>/iter-<l>/imitate", facts={"matches": lambda text: True}),
])


def parse_policy(text: str, allow: tuple[str, ...] = ("deepmimic", "checkpoint", "artifact")) -> PolicyRef:
    """Which policy source `text` names: 'deepmimic:<name>', else an existing checkpoint file, else
    an imitate artifact id (checked for the sources `allow`ed, in that order)."""
    for e in POLICY_SOURCES:
        matches: Callable[[str], bool] = e.facts["matches"]
        if e.name in allow and matches(text):
            return PolicyRef(e.name, text)
    raise ConfigError(f"policy {text!r}: expected {' or '.join(POLICY_SOURCES[a].summary for a in allow)}")


def is_deepmimic(text: Any) -> bool:
    """Whether `text` is a 'deepmimic:<name>' reference."""
    return isinstance(text, str) and _is_deepmimic(text)
