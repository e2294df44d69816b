"""Small file helpers shared by `bivo_jax`, `planners` and `sweeps`: atomic writes, TOML reading,
output checks.

Host-side standard library only: the planner's worker processes import it."""

from __future__ import annotations

import os
import tempfile
import tomllib
from pathlib import Path
from typing import Any, Callable


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None], *, make_parents: bool = False) -> Path:
    """Write through a temporary file in the same directory, fsync, then os.replace it into place.

    `write(tmp)` writes the whole file at `tmp`. With `make_parents` the parent
    directory is created first. On any error the temporary file is removed.
    """
    path = Path(path)
    if make_parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        # mkstemp makes the file 0600; give it the mode an ordinary open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)
        write(tmp_path)
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str, *, make_parents: bool = False) -> Path:
    """`atomic_write` of a UTF-8 text file."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), make_parents=make_parents)


def load_toml(path: str | os.PathLike, what: str = "file") -> dict[str, Any]:
    """Parse a TOML file; a missing, unreadable or malformed one raises ValueError naming it.

    `what` names the kind of file in the messages, e.g. "config file".
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"{path}: {what} not found") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read {what} ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.start}); a {what} must be TOML") from None


def check_output_dir(path: str | os.PathLike, where: str, field: str = "out") -> Path:
    """Make sure results can be written under the directory `path` before computing them.

    Creates it (and its parents) if missing. A path that is an existing file, a
    directory that cannot be created or is not writable raises a ValueError
    `"<where>: <field> = <path>: <why>"`.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{where}: {field} = {path}: is an existing file, not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{where}: {field} = {path}: cannot create the directory ({exc.strerror})") from None
    try:
        tempfile.TemporaryFile(dir=path).close()
    except OSError as exc:
        raise ValueError(f"{where}: {field} = {path}: cannot write in the directory ({exc.strerror})") from None
    return path
