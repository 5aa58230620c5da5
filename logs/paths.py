"""Where a command may write (a log, a report, a plot, an export): a bad output path is refused, naming the
option and the path, before any work starts, not by the first write after a run. Every layer's output
options use this; each passes its own error class (exit 2 at its CLI)."""

from __future__ import annotations

import os
from pathlib import Path

from logs.errors import LogInputError


def check_out_dir(path: str | os.PathLike[str], option: str,
                  error: type[Exception] = LogInputError) -> Path:
    """The folder an option writes into (made later if missing); `error` names the option and the path
    when it, or a folder above it, is a file, so a bad path is refused before any work, not by the
    first write."""
    p = Path(path)
    _check_parents(p, option, error)
    if p.exists() and not p.is_dir():
        raise error(f"{option} {p}: is a file, not a folder")
    return p


def check_out_file(path: str | os.PathLike[str], option: str,
                   error: type[Exception] = LogInputError) -> Path:
    """The file an option writes (its folder made later if missing); `error` names the option and the
    path when it is a folder or a folder above it is a file (see check_out_dir)."""
    p = Path(path)
    if p.is_dir():
        raise error(f"{option} {p}: is a folder, not a file")
    _check_parents(p, option, error)
    return p


def _check_parents(p: Path, option: str, error: type[Exception]) -> None:
    """The nearest existing folder above `p` must be a folder: a file there makes every write fail."""
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise error(f"{option} {p}: {parent} is a file, not a folder")
            return
