"""The commands that make each stage's artifacts, registered by the caller (the stage declarations
register theirs, `stages._common.Stage`): the remedy of a missing-artifact error and the report's
lineage. The store never imports the stages; a stage not registered yet has no remedy."""

from __future__ import annotations

from typing import Any

# stage -> (template with {run}, {it}, {variant}; the variant's default), {variant} standing for the
# first word of the artifact's variant (its default where the id has none).
MAKE_COMMANDS: dict[str, tuple[str, str]] = {}


def register_make_command(stage: str, template: str, default_variant: str = "") -> None:
    """Record the command that makes `stage`'s artifacts ({run}, {it}, {variant} filled in)."""
    MAKE_COMMANDS[stage] = (template, default_variant)


def make_command(stage: str, run: str, iteration: Any, variant: str | None) -> str | None:
    """The command that makes the artifact (stage, run, iteration, variant), or None if unknown."""
    if stage not in MAKE_COMMANDS:
        return None
    template, default = MAKE_COMMANDS[stage]
    return template.format(run=run, it=iteration, variant=(variant or default).split("-")[0])


def make_command_for(run: str, it: str, name: str, stage: str | None = None, variant: str | None = None) -> str | None:
    """The command that makes `run/it/name`: its stage (and variant) as given, or else the longest
    registered stage prefix of `name`."""
    if stage is None:
        stage = next((s for s in sorted(MAKE_COMMANDS, key=len, reverse=True)
                      if name == s or name.startswith(s + "-")), None)
        if stage is None:
            return None
        variant = name[len(stage) + 1:] or ""
    return make_command(stage, run, it[5:], variant)
