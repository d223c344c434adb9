"""Write outputs under a temporary name and rename, so a failure never leaves half a file.

A temporary file is named ``.<name>.<pid>.<random>.tmp``. A process killed outright (SIGKILL,
a machine that stops) cannot remove its own, so the next write of the same output removes the
leftovers of processes that no longer run.

The rename replaces whatever stands at the output path, so :func:`check_output` refuses, before
any work, an output that is not a regular file (a device, a folder, a link) or that is one of
the command's own inputs; :func:`atomic_path` refuses the first kind again when it writes.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from ..errors import DgclocError


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Remove temporary files of ``path`` left by processes that are gone."""
    removed = []
    for tmp in Path(path).parent.glob(f".{Path(path).name}.*.tmp"):
        pid = tmp.name[len(Path(path).name) + 2:].split(".", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _process_alive(int(pid)):
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def _check_replaceable(path: Path) -> None:
    if str(path) in ("", "."):
        raise DgclocError("an output path is empty")
    if path.is_symlink() or (path.exists() and not path.is_file()):
        what = ("a link" if path.is_symlink() else "a folder" if path.is_dir()
                else "not a regular file (a device or a pipe)")
        raise DgclocError(f"the output is {what}: dgcloc writes only regular files, and would "
                          "replace it; give another output path", path)


def check_output(path: Path, inputs: Iterable[Path | None] = ()) -> Path:
    """``path`` as an output that may be written, checked before any work: a regular file
    or nothing, and none of ``inputs`` (the command's own input files)."""
    path = Path(path)
    _check_replaceable(path)
    for given in inputs:
        if given is not None and Path(given).exists() and path.exists() \
                and os.path.samefile(given, path):
            raise DgclocError("the output is one of this command's inputs, which writing it "
                              "would destroy; give another output path", path)
    return path


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it into place only on success."""
    path = Path(path)
    _check_replaceable(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp",
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates 0600 files; outputs should get the usual permissions (0666 & ~umask).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
