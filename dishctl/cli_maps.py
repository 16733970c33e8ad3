"""`dishctl maps ...`: navigation maps as data (the library is `dishctl.planning.mapgen`).

    dishctl maps generate --kind clutter --level hard --seed 0 --count 20
    dishctl maps generate --kind trap --depth 3 --mouth 2.2 --out my-maps/

Each map is checked feasible for the walker before it is written (its footprint and turning radii:
`dishctl.planning.walker.WalkerLimits`, overridable with --set walker.<field>=value); an infeasible
draw is redrawn, and a request with no feasible draw is refused with one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

maps_app = typer.Typer(no_args_is_help=True, help="Generate navigation maps (seeded clutter and traps, checked feasible).")

DEFAULT_OUT = Path("configs/maps/generated")


@maps_app.command("generate")
def generate(
    kind: str = typer.Option("clutter", "--kind", help="clutter (cylinders and boxes) or trap (a U around the start)."),
    level: Optional[str] = typer.Option(None, "--level", help="easy, medium or hard (default medium); given parameters override it."),
    seed: int = typer.Option(0, "--seed", help="Seed of the first map; map i of --count uses seed + i."),
    count: int = typer.Option(1, "--count", min=1, max=1000, help="How many maps (seeds seed .. seed + count - 1)."),
    density: Optional[float] = typer.Option(None, "--density", help="clutter: obstacles per m^2 of the field between start and goal."),
    gap: Optional[float] = typer.Option(None, "--gap", help="clutter: least clear distance [m] between two obstacles."),
    depth: Optional[float] = typer.Option(None, "--depth", help="trap: length of the U's arms [m]."),
    mouth: Optional[float] = typer.Option(None, "--mouth", help="trap: clear width [m] between the arms."),
    attempts: int = typer.Option(20, "--attempts", min=1, help="Draws per map before an infeasible request is refused."),
    out_dir: Path = typer.Option(DEFAULT_OUT, "--out", help="Folder the YAML files go to (<kind>-<level>-s<seed>.yaml)."),
    sets: Optional[list[str]] = typer.Option(None, "--set", help="Walker limits: --set walker.body_radius=0.5 (repeatable)."),
    force: bool = typer.Option(False, "--force", help="Overwrite a file of the same name with other content."),
) -> None:
    """Write seeded obstacle fields as map YAML, each checked feasible for the walker first."""
    from dishctl.cli_common import guard, out

    def go() -> None:
        from dishctl.configio import override
        from dishctl.errors import ConfigError
        from dishctl.planning import mapgen
        from dishctl.planning.walker import WalkerLimits

        updates = {}
        for s in sets or []:
            key, _, value = s.partition("=")
            if not key.startswith("walker.") or not value:
                raise ConfigError(f"--set {s}: expected walker.<field>=value")
            updates[key.removeprefix("walker.")] = value  # validated (and read as a number) by override
        walker = override(WalkerLimits(), updates, "walker")
        for i in range(count):
            gen = mapgen.generate(kind, level, seed + i, walker, attempts, density=density, gap=gap, depth=depth, mouth=mouth)
            path = mapgen.write(gen, out_dir, force=force)
            f = gen.feasibility
            n = len(gen.spec.obstacles)
            out.print(f"wrote {path}: {n} obstacle{'' if n == 1 else 's'}, route {f.route_length:.1f} m for the walker"
                      + (f" (draw {gen.attempts})" if gen.attempts > 1 else ""), highlight=False, soft_wrap=True)

    guard(go)
