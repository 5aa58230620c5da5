"""Reading the TOML files a test team writes (matrix, dispersions): one place for how a file can be bad."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from procedures.errors import ProcedureError


def read_toml(path: Path, kind: str, error: type[ProcedureError]) -> dict[str, Any]:
    """The file's TOML table; `error` names the file and what was wrong (missing, a directory, not UTF-8,
    unreadable, not TOML). `kind` is what the file should be, e.g. "matrix file"."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise error(f"{path}: no such {kind}") from exc
    except IsADirectoryError as exc:
        raise error(f"{path}: is a directory, not a {kind}") from exc
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not a UTF-8 text file (byte {exc.start}: {exc.reason})") from exc
    except OSError as exc:
        raise error(f"{path}: cannot read the {kind}: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from exc
