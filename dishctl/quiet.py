"""Silencing C-level output (pybullet's build banner, `b3Warning ... urdfdom` lines) at the file
descriptors, where Python's own `sys.stdout` redirection cannot reach.

`quiet_c_output()` points descriptors 1 and 2 at the null device for the duration of a block; where
`sys.stdout` / `sys.stderr` write to those very descriptors (a terminal, a pipe), they are swapped for
duplicates of the original descriptors, so Python-level printing (rich tables, progress bars) still
gets through. Processes spawned inside the block inherit the silenced descriptors.

`DISHCTL_VERBOSE=1` in the environment (the CLI's `--verbose` sets it) turns the silencing off
everywhere, worker processes included.
"""

from __future__ import annotations

import ctypes
import io
import os
import sys
from contextlib import contextmanager
from typing import Any, Iterator

VERBOSE_ENV = "DISHCTL_VERBOSE"


def verbose() -> bool:
    """Whether C-level output is wanted (`DISHCTL_VERBOSE` set to anything but '', '0', 'false', 'no')."""
    return os.environ.get(VERBOSE_ENV, "").strip().lower() not in ("", "0", "false", "no")


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


@contextmanager
def quiet_c_output(enabled: bool | None = None) -> Iterator[None]:
    """Send whatever is written to descriptors 1 and 2 inside the block to the null device.

    enabled: None (default) silences unless `DISHCTL_VERBOSE` is set; False leaves all as is."""
    if enabled is None:
        enabled = not verbose()
    if not enabled:
        yield
        return
    saved: dict[int, int] = {}
    swapped: list[tuple[str, Any]] = []
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd, name in ((1, "stdout"), (2, "stderr")):
            stream = getattr(sys, name)
            try:
                if stream is not None:
                    stream.flush()
                saved[fd] = os.dup(fd)
            except (OSError, ValueError):
                continue
            try:
                on_fd = stream is not None and stream.fileno() == fd
            except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
                on_fd = False  # e.g. under a test runner or a notebook: Python-level output is not on the fd
            if on_fd:
                clone = io.TextIOWrapper(os.fdopen(os.dup(saved[fd]), "wb"), encoding=getattr(stream, "encoding", None)
                                         or "utf-8", errors="replace", line_buffering=True, write_through=True)
                swapped.append((name, stream))
                setattr(sys, name, clone)
            os.dup2(null, fd)
        yield
    finally:
        _flush_c_stdio()  # C buffers written inside the block go to the null device, not out later
        for fd, dup in saved.items():
            os.dup2(dup, fd)
            os.close(dup)
        for name, stream in swapped:
            clone = getattr(sys, name)
            setattr(sys, name, stream)
            try:
                clone.close()
            except OSError:
                pass
        os.close(null)
