"""Atomic file writes (a killed process never leaves a half-written result or checkpoint) and
append-only CSV logs."""

from __future__ import annotations

import csv
import errno
import io
import json
import math
import numbers
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

_PROC_STATUS = Path("/proc/self/status")
"""Where Linux (4.7 and later) shows the process's umask without changing it."""


def current_umask() -> int:
    """The process's file-mode creation mask (umask), e.g. 0o022.

    Read from /proc/self/status where it is available. Elsewhere the only way is
    ``os.umask``, which sets the mask to read it: it is set to 0o077 for that moment and put
    back at once, so that a file another thread creates meanwhile is at worst private, never
    more open than intended (0o000 would make it world-writable).
    """
    try:
        for line in _PROC_STATUS.read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, IndexError, ValueError):
        pass
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


def _sync_directory(directory: Path) -> None:
    """Flush a directory's entries (a rename) to the disk, where the filesystem allows it."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems cannot sync a directory; the rename still happened
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it onto ``path``.

    The file gets the mode ``open()`` would give a new file, 0o666 less the umask, rather
    than the 0o600 of the temporary file, so that colleagues can read results. The file and
    then its directory are flushed to the disk, so that a power cut leaves the old file or the
    new one, never an empty one (a robot's computer on a battery).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise OSError(e.errno, f"could not write {path}: {e.strerror or e}") from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        # After write, which may have put its own file there (a 0o600 one if it too saves
        # through a temporary file).
        os.chmod(tmp, 0o666 & ~current_umask())
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
        _sync_directory(path.parent)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OSError(e.errno, f"could not write {path}: {e.strerror or e}") from None
    except RuntimeError as e:
        full = _short_write(e, path.parent)
        tmp.unlink(missing_ok=True)
        if full:
            raise OSError(errno.ENOSPC, f"could not write {path}: no space left on device") from e
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _short_write(error: RuntimeError, directory: Path) -> bool:
    """Whether a writer's RuntimeError is a full disk: PyTorch's zip writer reports a short
    write as "unexpected pos …" rather than as an OSError."""
    if "unexpected pos" in str(error):
        return True
    try:
        return shutil.disk_usage(directory).free < 1 << 20
    except OSError:
        return False


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Atomically write ``text`` to ``path``."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_json(path: str | os.PathLike[str], data: Any) -> Path:
    """Atomically write ``data`` as indented JSON (NaN and infinities are refused)."""
    return write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def _csv_cell(value: Any) -> str:
    """One CSV cell: a missing or NaN value empty, an integer as such, a real number as its
    shortest round-trip repr, anything else as text."""
    if value is None or isinstance(value, bool):
        return "" if value is None else str(value)
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        number = float(value)
        return "" if math.isnan(number) else repr(number)
    return str(value)


class CsvLog:
    """A CSV file of rows (dicts) that grows by one appended line per row.

    Rewriting a whole log per row costs time quadratic in its length: at the ``paper``
    preset's ~15 000 updates a run, 10 seeds' ``metrics.csv`` rewritten every update took
    longer than training itself. So a row is appended, and the file is rewritten (atomically)
    only when a row brings a column the header lacks (a validation's figures, say) and at the
    first write of the process, which drops any rows a killed run wrote after the checkpoint
    it resumes from. Either way the bytes are those of writing every row at once, the header
    the columns in order of first appearance.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._columns: dict[str, None] | None = None

    def write(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Bring the file to ``rows``, of which only the last is new since the previous call."""
        if not rows:
            return
        last = rows[-1]
        if self._columns is not None and all(key in self._columns for key in last):
            line = io.StringIO()
            self._writer(line).writerow(_csv_cell(last.get(k)) for k in self._columns)
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(line.getvalue())
            return
        columns = dict.fromkeys(key for row in rows for key in row)
        text = io.StringIO()
        writer = self._writer(text)
        writer.writerow(columns)
        writer.writerows([_csv_cell(row.get(k)) for k in columns] for row in rows)
        write_text(self.path, text.getvalue())
        self._columns = columns

    @staticmethod
    def _writer(stream: io.StringIO) -> Any:
        return csv.writer(stream, lineterminator="\n")
