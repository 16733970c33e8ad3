"""Reading what a shipped artifact's manifest records: the command that made it."""

import shlex


def recorded_command(manifest: dict) -> tuple[list[str], dict[str, str]]:
    """The --set values and the --init / --policy options of the command in an artifact's manifest."""
    words = shlex.split(manifest["command"])
    pairs = list(zip(words, words[1:]))
    return [v for k, v in pairs if k == "--set"], {k[2:]: v for k, v in pairs if k in ("--init", "--policy")}
