"""Atomic writes: a file is either the old one or the complete new one, and a folder of results is replaced as
a whole, never mixed.

A single file is written to a temporary name beside it, fsynced and renamed over it. A folder is written
into a staging folder beside it (``.NAME.poecal-PID-XXXX``), fsynced, and exchanged with the target in one
step (Linux ``renameat2(RENAME_EXCHANGE)``; where that is unavailable, the old folder is renamed aside and the
new one into place, so that a reader finds the complete old folder, the complete new one, or, for an
instant, none). The old content is then deleted. A run killed at any point leaves the target complete and at
most a staging folder beside it, which the next write to that target removes.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import os
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import InputError

__all__ = ["STAGING", "numpy_values", "atomic_path", "check_regular", "umask", "write_text", "write_bytes", "write_table",
           "arrow_array", "integers", "numpy_column", "fsync_tree", "fsync_dir", "exchange", "staging_folders", "staged_folder"]

STAGING = ".poecal-"  # marker in the names of staging folders: .NAME.poecal-PID-RANDOM


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``target``; on success it is fsynced and renamed over ``target``.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_path(d / "a.txt") as tmp:
    ...     _ = tmp.write_text("complete")
    >>> (d / "a.txt").read_text()
    'complete'
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb") as f:
            os.fsync(f.fileno())
        os.chmod(tmp_path, 0o666 & ~umask())  # mkstemp makes 0600; results get the usual permissions
        os.replace(tmp_path, target)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def check_regular(path: str | os.PathLike, what: str) -> None:
    """Refuse an existing input that is not a regular file (or a folder): a device such as ``/dev/zero`` has no
    end and no size to check, and reading a named pipe blocks until someone writes to it.

    >>> check_regular("/dev/null", "URDF")
    Traceback (most recent call last):
    ...
    poecal.errors.InputError: /dev/null: not a regular file (a character device); give the URDF file itself
    """
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return  # a missing path: the reader's own "not found" names what to give
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return
    kind = ("a character device" if stat.S_ISCHR(mode) else "a block device" if stat.S_ISBLK(mode)
            else "a named pipe" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a file")
    raise InputError(f"{path}: not a regular file ({kind}); give the {what} file itself")


def umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(target: str | os.PathLike, text: str) -> None:
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes(target: str | os.PathLike, data: bytes) -> None:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def write_table(target: str | os.PathLike, columns, metadata: dict | None = None) -> None:
    """Write a table as Parquet atomically: a mapping of column name -> 1-D array, or a pandas DataFrame;
    ``metadata``: JSON-able values stored in the file's schema metadata under ``poecal.<key>``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if hasattr(columns, "to_dict") and hasattr(columns, "columns"):  # a DataFrame
        table = pa.Table.from_pandas(columns, preserve_index=False)
    else:
        names = list(columns)
        table = pa.Table.from_arrays([arrow_array(columns[k]) for k in names], names=names)
    if metadata:
        import json

        extra = {f"poecal.{k}".encode(): json.dumps(v).encode() for k, v in metadata.items()}
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **extra})
    with atomic_path(target) as tmp:
        pq.write_table(table, tmp)


def arrow_array(v):
    """A 1-D numpy array (numbers, booleans or strings) as an Arrow array, built from its buffers: pyarrow's
    own conversion imports pandas (0.3 s), which a calibration does not otherwise need."""
    import numpy as np
    import pyarrow as pa

    a = np.asarray(v)
    if a.ndim != 1:
        a = a.reshape(-1)
    n = a.size
    if a.dtype.kind == "b":
        return pa.Array.from_buffers(pa.bool_(), n, [None, pa.py_buffer(np.packbits(a, bitorder="little"))])
    if a.dtype.kind in ("U", "S", "O"):
        encoded = [b"" if x is None else str(x).encode("utf-8") for x in a.tolist()]
        offsets = np.zeros(n + 1, np.int64)
        offsets[1:] = np.cumsum([len(x) for x in encoded])
        # Arrow's string has 32-bit offsets, large_string 64-bit (built directly: a cast loads pyarrow.compute,
        # 40-80 ms)
        small = offsets[-1] < 2**31
        return pa.Array.from_buffers(pa.string() if small else pa.large_string(), n,
                                     [None, pa.py_buffer(offsets.astype(np.int32) if small else offsets),
                                      pa.py_buffer(b"".join(encoded))])
    if a.dtype.kind in ("i", "u"):
        a = np.ascontiguousarray(a, np.int64)
        return pa.Array.from_buffers(pa.int64(), n, [None, pa.py_buffer(a)])
    a = np.ascontiguousarray(a, np.float64)
    return pa.Array.from_buffers(pa.float64(), n, [None, pa.py_buffer(a)])


def integers(chunk):
    """An Arrow integer array's values (nulls as whatever their slots hold) as a numpy array of its own integer
    type, from its buffer (Arrow's cast would load pyarrow.compute: 40-80 ms of a command's start)."""
    import numpy as np

    dtype = np.dtype(str(chunk.type))  # int8 ... uint64: the same names in both
    return np.frombuffer(chunk.buffers()[1], dtype)[chunk.offset: chunk.offset + len(chunk)].copy()


def numpy_column(column):
    """A numeric Arrow column (chunked or not) as a float64 numpy array, nulls as NaN, from its buffers."""
    import numpy as np
    import pyarrow as pa

    chunks = column.chunks if hasattr(column, "chunks") else [column]
    out = []
    for c in chunks:
        if pa.types.is_integer(c.type):
            # (int64 nanosecond stamps, 1.7e18, exceed float64's exact integers: rounded, 256 ns resolution kept)
            v = integers(c).astype(np.float64)
        else:
            if not pa.types.is_float64(c.type):
                c = c.cast(pa.float64(), safe=False)
            v = np.frombuffer(c.buffers()[1], dtype=np.float64)[c.offset: c.offset + len(c)].copy()
        if c.null_count:
            valid = np.unpackbits(np.frombuffer(c.buffers()[0], np.uint8), bitorder="little")
            v[~valid[c.offset: c.offset + len(c)].astype(bool)] = np.nan
        out.append(v)
    return np.concatenate(out) if out else np.zeros(0)


def numpy_values(column):
    """An Arrow column (chunked or not) as numpy without pandas (pyarrow's ``to_numpy`` imports it): integers
    as int64 (float64 with NaN where null), floats as float64, booleans as bool, anything else (strings) as an
    object array of Python values."""
    import numpy as np
    import pyarrow as pa

    t = column.type
    if pa.types.is_integer(t) and not column.null_count:
        chunks = column.chunks if hasattr(column, "chunks") else [column]
        parts = [integers(c).astype(np.int64) for c in chunks]
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)
    if pa.types.is_integer(t) or pa.types.is_floating(t):
        return numpy_column(column)
    values = column.to_pylist()
    if pa.types.is_boolean(t) and not column.null_count:
        return np.array(values, dtype=bool)
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


def fsync_tree(folder: Path) -> None:
    """fsync every file and folder below ``folder`` (and itself), so that a rename publishes durable content."""
    for dirpath, _, names in os.walk(folder):
        for n in names:
            p = os.path.join(dirpath, n)
            if os.path.islink(p):
                continue
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(dirpath))


def fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _renameat2():
    lib = ctypes.util.find_library("c")
    if lib is None:
        return None
    try:
        fn = ctypes.CDLL(lib, use_errno=True).renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return fn


def exchange(a: Path, b: Path) -> bool:
    """Swap the two paths in one atomic step (both must exist); False where the system cannot."""
    fn = _renameat2()
    if fn is None:
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def staging_folders(target: Path) -> list[Path]:
    """Staging folders left beside ``target`` by runs that are no longer alive."""
    out = []
    prefix = f".{target.name}{STAGING}"
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return out
    for p in entries:
        if not p.name.startswith(prefix) or not p.is_dir() or p.is_symlink():
            continue
        pid = p.name[len(prefix):].split("-", 1)[0]
        if pid.isdigit() and _alive(int(pid)):
            continue
        out.append(p)
    return out


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def staged_folder(target: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty staging folder beside ``target``; when the block completes, the staging folder replaces
    ``target`` as a whole (see the module docstring); when it raises, ``target`` is left exactly as it was."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    for old in staging_folders(target):
        shutil.rmtree(old, ignore_errors=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{target.name}{STAGING}{os.getpid()}-", dir=target.parent))
    try:
        yield stage
        os.chmod(stage, 0o777 & ~umask())
        fsync_tree(stage)
        if target.exists():
            if not exchange(stage, target):
                aside = Path(tempfile.mkdtemp(prefix=f".{target.name}{STAGING}{os.getpid()}-", dir=target.parent))
                os.rmdir(aside)
                os.rename(target, aside)
                os.rename(stage, target)
                stage = aside
        else:
            os.rename(stage, target)
        fsync_dir(target.parent)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
