"""What every CLI module shares: the consoles, the global `--verbose` state, and `guard`, which
turns a user's mistake (`DishError`, a bad path) into one red line and a non-zero exit, an
interrupt into exit 130, and a bug into one line (the traceback with --verbose)."""

from __future__ import annotations

from typing import Any, Callable

import typer
from rich.console import Console
from rich.markup import escape

from dishctl.errors import DishError

out = Console()
err = Console(stderr=True)
STATE = {"verbose": False}


def fail(exc: DishError) -> None:
    err.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
    raise typer.Exit(code=getattr(exc, "exit_code", 2))


def guard(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except DishError as exc:
        fail(exc)
    except KeyboardInterrupt:
        err.print("[yellow]interrupted[/]: finished work is kept; rerun the same command to resume")
        raise typer.Exit(code=130) from None
    except (typer.Exit, typer.Abort, SystemExit):
        raise
    except OSError as exc:  # a folder or file the user pointed at: unreadable, not a folder, disk full
        if STATE["verbose"]:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        err.print(f"[bold red]error:[/] {escape(f'{where}{exc.strerror or exc}')}", highlight=False, soft_wrap=True)
        raise typer.Exit(code=2) from None
    except Exception as exc:  # noqa: BLE001  (a bug: one line for the user, the traceback with --verbose)
        if STATE["verbose"]:
            raise
        first = (str(exc).strip().splitlines() or [""])[0][:300]
        err.print(f"[bold red]internal error:[/] {type(exc).__name__}: {escape(first)} (rerun with --verbose for the traceback)",
                  highlight=False, soft_wrap=True)
        raise typer.Exit(code=1) from None
