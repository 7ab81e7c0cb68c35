"""Shared plumbing of the commands: logging, one-line errors, atomic outputs, JSON."""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import re
import shutil
import socket
import sys
import tempfile
from pathlib import Path
from typing import Callable, Iterator

from recon.io import to_jsonable, write_json  # noqa: F401 - re-exported for the commands

logger = logging.getLogger("pipelines")


class UserError(Exception):
    """A problem with the user's input or options; printed as one line, exit code 2."""


def setup_logging(quiet: bool = False, verbose: bool = False) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s: %(message)s", stream=sys.stderr, force=True)


def progress_enabled(quiet: bool) -> bool:
    return not quiet


def cli_entry(func: Callable[..., int | None]) -> Callable[..., int]:
    """Wrap a command's main(): known errors become one line on stderr and exit code 2
    (1 for unexpected errors, with the traceback only under DMCALIB_DEBUG=1)."""

    @functools.wraps(func)
    def wrapper(argv: list[str] | None = None) -> int:
        from calib.image_io import ImageReadError

        try:
            code = func(argv)
            return int(code or 0)
        except KeyboardInterrupt:
            print("error: interrupted; no partial output was kept", file=sys.stderr)
            return 130
        except (UserError, ImageReadError, FileNotFoundError, FileExistsError, ValueError) as exc:
            if os.environ.get("DMCALIB_DEBUG"):
                raise
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except Exception as exc:  # noqa: BLE001 - last-resort message for users
            if os.environ.get("DMCALIB_DEBUG"):
                raise
            print(f"error: {type(exc).__name__}: {exc} (set DMCALIB_DEBUG=1 for a traceback)", file=sys.stderr)
            return 1

    return wrapper


def _owner_tag() -> str:
    """`<pid>-<host>` of this process, as carried by the names of its temporary output folders."""
    host = re.sub(r"[^A-Za-z0-9.-]", "_", socket.gethostname()) or "host"
    return f"{os.getpid()}-{host}"


#: `.NAME.partial-<pid>-<host>-<random>` (a folder being written) and `.NAME.old-<pid>-<host>` (an
#: output being replaced); mkdtemp's random part has no "-", so the host may contain one.
_TEMP_DIR = re.compile(r"^\..+\.(?:partial-(?P<pid>\d+)-(?P<host>.+)-[a-z0-9_]+|old-(?P<opid>\d+)-(?P<ohost>.+))$")


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def clean_stale_partials(folder: str | Path) -> list[Path]:
    """Remove the temporary output folders in `folder` left by dead processes of this host (a run
    killed with `kill -9`); those of live processes and of other hosts are kept. Returns the removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    host = _owner_tag().split("-", 1)[1]
    removed = []
    for entry in folder.iterdir():
        m = _TEMP_DIR.match(entry.name)
        if m is None or not entry.is_dir():
            continue
        pid, owner = (m["pid"], m["host"]) if m["pid"] else (m["opid"], m["ohost"])
        if owner != host or _process_alive(int(pid)):
            continue
        shutil.rmtree(entry, ignore_errors=True)
        logger.info("removed %s (left by the dead process %s)", entry, pid)
        removed.append(entry)
    return removed


@contextlib.contextmanager
def atomic_output_dir(out: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside `out`; on success it replaces `out`, on failure it is removed.

    An existing `out` is only replaced when `overwrite` is true. The temporary name carries this
    process's PID and host, and stale temporary folders of dead processes beside `out` are removed
    first (`clean_stale_partials`).
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: output directory exists; pass --overwrite to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_partials(out.parent)
    tag = _owner_tag()
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{tag}-", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        old = out.with_name(f".{out.name}.old-{tag}")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def not_yet_available(name: str) -> Callable[[list[str] | None], int]:
    def main(argv: list[str] | None = None) -> int:
        print(f"{name}: not yet available in this version", file=sys.stderr)
        return 2

    return main
