"""The kernel cache: CasADi functions as generated C, compiled once and kept on disk, loaded as CasADi external
functions; CasADi's virtual machine when no C compiler works.

Cache: ``$POECAL_CACHE``, ``$XDG_CACHE_HOME/poecal`` or ``~/.cache/poecal``; each library under a key that names
what it computes and how it was built (:func:`poecal.estimation.compiled.structure_key` for the walking kernels,
:func:`function_key` for any function). It is trusted only as far as it is private: the folder is created 0700,
a folder or file owned by someone else or writable by group or others is refused, and every library is checked
against the SHA-256 recorded when it was built before it is loaded (a mismatch is rebuilt). A cache that cannot
be written falls back to a private temporary folder for the run; without a C compiler the functions run in
CasADi's virtual machine. Processes building one kernel take turns (an advisory lock per library); within a
process, :func:`compile_ahead` runs compilers on worker threads while CasADi itself stays in the calling thread.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import hashlib
import json
import os
import platform
import shutil
import stat
import subprocess
import tempfile
import warnings
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import casadi as cs

from .. import files
from ..errors import InputError, PoecalWarning, SolveError

__all__ = ["CFLAGS", "LARGE_CFLAGS", "cache_dir", "compiler", "cpu_identity", "CacheRefused", "signature",
           "generate_source", "compile_source", "load_kernel", "Kernel", "compile_ahead", "function_key",
           "function_kernel", "compiled_function", "compiled_functions"]

# -O3 compiles 10x slower and runs no faster; -march=native runs 18 % faster than a portable build, so the
# key names the CPU (a cache shared between machines never loads code built for another instruction set)
CFLAGS = ("-O2", "-march=native", "-fPIC", "-shared", "-std=c99")


def cache_dir() -> Path:
    """``$POECAL_CACHE``, else ``$XDG_CACHE_HOME/poecal``, else ``~/.cache/poecal``."""
    if os.environ.get("POECAL_CACHE"):
        return Path(os.environ["POECAL_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "poecal"


def compiler() -> str | None:
    """The C compiler to use (``$CC``, else cc/gcc/clang on PATH), or None: then the VM is used."""
    if os.environ.get("POECAL_NO_COMPILE"):
        return None
    cc = os.environ.get("CC")
    if cc and shutil.which(cc):
        return cc
    for name in ("cc", "gcc", "clang"):
        if shutil.which(name):
            return name
    return None


@functools.lru_cache(maxsize=None)
def cpu_identity() -> str:
    """The CPU model and instruction-set flags (Linux ``/proc/cpuinfo``), else what the platform reports."""
    try:
        info = Path("/proc/cpuinfo").read_text(errors="replace").splitlines()
    except OSError:
        info = []
    wanted = ("model name", "flags", "Features", "CPU part", "isa")
    seen = {}
    for line in info:
        k, _, v = line.partition(":")
        if k.strip() in wanted and k.strip() not in seen:
            seen[k.strip()] = v.strip()
    return repr(sorted(seen.items())) if seen else f"{platform.machine()} {platform.processor()}"


class CacheRefused(InputError):
    """A kernel cache that others could write: poecal will not load code from it."""


def _check_private(path: Path, what: str) -> None:
    """Refuse ``path`` unless it is owned by this user and writable by no one else."""
    st = path.lstat()
    if stat.S_ISLNK(st.st_mode):
        raise CacheRefused(f"{path}: the kernel {what} is a symbolic link; poecal loads compiled code only from "
                           f"a private folder: remove it or set POECAL_CACHE to a folder only you can write")
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        raise CacheRefused(f"{path}: the kernel {what} belongs to uid {st.st_uid}, not to you; poecal loads "
                           "compiled code only from a folder only you can write: set POECAL_CACHE to one")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise CacheRefused(f"{path}: the kernel {what} is writable by group or others; check its content, then "
                           f"chmod go-w it (or remove it), or set POECAL_CACHE to a private folder")


@functools.lru_cache(maxsize=None)
def _temporary_cache() -> Path:
    d = Path(tempfile.mkdtemp(prefix="poecal-kernels-"))  # 0700, this process only
    atexit.register(shutil.rmtree, d, True)
    return d


def _usable_cache() -> tuple[Path, bool]:
    """(folder, writable): the user's kernel cache, created 0700 if missing, checked to be private; a temporary
    private folder for this run when the cache cannot be used (said once)."""
    d = cache_dir()
    try:
        if not d.exists():
            d.mkdir(mode=0o700, parents=True)
        elif not d.is_dir():
            raise NotADirectoryError(f"{d} is not a folder")
    except OSError as e:
        _note(f"kernel cache {d} cannot be used ({e.strerror or e}); compiling into a temporary folder for this "
              "run (set POECAL_CACHE to a writable folder to keep them)")
        return _temporary_cache(), True
    _check_private(d, "cache folder")
    return d, os.access(d, os.W_OK | os.X_OK)


def _note(message: str) -> None:
    warnings.warn(message, PoecalWarning, stacklevel=3)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _verified(so: Path, record: Path) -> bool:
    """True when ``so`` is the library recorded in ``record`` (both private to this user)."""
    if not (so.exists() and record.exists()):
        return False
    _check_private(so, "file")
    _check_private(record, "file")
    try:
        want = json.loads(record.read_text())["sha256"]
    except (ValueError, KeyError, OSError):
        return False
    return _digest(so) == want


def _write_durably(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


#: The slow-path notes already given in this process: each is said once, not per kernel.
_SAID: set[str] = set()


def _fallback(d: Path, why: str) -> bool:
    """Say once that kernels run on CasADi's virtual machine (correct, several times slower) and why."""
    if why not in _SAID:
        _SAID.add(why)
        _note(f"kernel cache {d}: {why}; the kernels run on CasADi's virtual machine for this run (the same "
              "results, several times slower): free space there or set POECAL_CACHE to a writable folder")
    return False


def generate_source(f: cs.Function, reverse: bool = False) -> str:
    """The C code of ``f`` (with its reverse derivative ``adj1_<name>``, which CasADi's external function finds by
    that name, if ``reverse``). CasADi's symbolic objects are not thread-safe: call this in the thread that owns
    them (:func:`compile_ahead` does; the compiler itself may run anywhere)."""
    with tempfile.TemporaryDirectory(prefix="poecal-source-") as tmp:
        cg = cs.CodeGenerator(f"{f.name()}.c", {"casadi_real": "double"})
        cg.add(f)
        if reverse:
            cg.add(f.reverse(1))
        cg.generate(tmp + os.sep)
        return (Path(tmp) / f"{f.name()}.c").read_text()


def compile_source(source: str, function: str, sig: str, d: Path, so: Path, record: Path,
                       cflags: tuple[str, ...] = CFLAGS) -> bool:
    """Compile the C ``source`` of the function named ``function`` (signature ``sig``) into ``so`` with its digest
    in ``record``; False when no compiler works (or the cache cannot take the library: a full disk), said once.
    No CasADi here: it runs on a worker thread for :func:`compile_ahead`."""
    cc = compiler()
    if cc is None:
        return False
    try:
        with tempfile.TemporaryDirectory(dir=d) as tmp:
            src = Path(tmp) / f"{function}.c"
            src.write_text(source)
            out = Path(tmp) / so.name
            try:
                subprocess.run([cc, *cflags, str(src), "-o", str(out), "-lm"], check=True, capture_output=True,
                               timeout=600)
            except subprocess.CalledProcessError as e:
                first = (e.stderr or b"").decode(errors="replace").strip().splitlines()[-1:] or ["no output"]
                return _fallback(d, f"{cc} failed to compile a kernel ({first[0][:160]})")
            except (subprocess.TimeoutExpired, OSError) as e:
                return _fallback(d, f"{cc} could not compile a kernel ({type(e).__name__})")
            data = out.read_bytes()
        # the library first, then its record: a reader that finds a record finds the library it describes
        _write_durably(so, data)
        _write_durably(record, json.dumps({"sha256": hashlib.sha256(data).hexdigest(), "function": function,
                                           "signature": sig, "cflags": list(cflags), "compiler": cc}).encode())
    except OSError as e:  # a full or failing disk
        for p in (so, record):
            with contextlib.suppress(OSError):
                p.unlink()
        return _fallback(d, f"cannot write a compiled kernel ({os.strerror(e.errno) if e.errno else e})")
    files.fsync_dir(d)
    return True


def _build(f: cs.Function, d: Path, so: Path, record: Path, cflags: tuple[str, ...] = CFLAGS,
           reverse: bool = False) -> bool:
    """Generate and compile ``f`` (:func:`generate_source`, :func:`compile_source`) into ``so`` and ``record``."""
    if compiler() is None:
        return False
    try:
        source = generate_source(f, reverse)
    except (OSError, RuntimeError) as e:  # a full or failing disk (CasADi's generator raises RuntimeError)
        why = os.strerror(e.errno) if isinstance(e, OSError) and e.errno else str(e).splitlines()[0][:160]
        return _fallback(d, f"cannot write a compiled kernel ({why})")
    return compile_source(source, f.name(), signature(f), d, so, record, cflags)


def signature(f: cs.Function) -> str:
    """The inputs' and outputs' sparsity patterns: a loaded library must have the signature it was built with."""
    return repr([[f.sparsity_in(i).serialize() for i in range(f.n_in())],
                 [f.sparsity_out(i).serialize() for i in range(f.n_out())]])


def load_kernel(build: Callable[[], cs.Function], function: str, key: str, cflags: tuple[str, ...] = CFLAGS,
                reverse: bool = False) -> tuple[cs.Function, bool]:
    """The function ``build()`` makes (named ``function``) from the kernel cache (compiled on first use; the
    symbolic function is built only then), or the symbolic function itself (the virtual machine) when no
    compiler works. A cached library is loaded only when it is private to this user and its content matches
    the digest recorded when it was built; a corrupt one is rebuilt. ``reverse``: the library also holds the
    reverse derivative, so that CasADi can differentiate the loaded function once. A kernel being compiled
    ahead (:func:`compile_ahead`) is waited for."""
    if compiler() is None:
        return build(), False
    d, writable = _usable_cache()
    name = f"{function}_{key}"
    so, record = d / f"{name}.so", d / f"{name}.json"
    pending = _AHEAD.pop(str(so), None)
    if pending is not None:
        # whatever became of it (done, failed, cancelled), the cache is checked below as for any kernel
        with contextlib.suppress(Exception):
            pending.result()
    with _building(d, name, writable):  # another process building this kernel finishes first: no second build
        return _load_or_build(build, function, d, writable, name, so, record, cflags, reverse)


@dataclass(frozen=True)
class Kernel:
    """A kernel as the cache knows it: what builds its symbolic function, its name and cache key, and how it
    is compiled (:func:`load_kernel`'s arguments)."""

    build: Callable[[], cs.Function]
    function: str
    key: str
    cflags: tuple[str, ...] = CFLAGS
    reverse: bool = False

    @property
    def library(self) -> str:
        """The cached library's name (without the folder and suffix)."""
        return f"{self.function}_{self.key}"

    def load(self) -> tuple[cs.Function, bool]:
        """:func:`load_kernel`: (function, is_compiled)."""
        return load_kernel(self.build, self.function, self.key, self.cflags, self.reverse)


#: Kernels being compiled on a worker thread (:func:`compile_ahead`), by library path; :func:`load_kernel`
#: takes its entry and waits for it. Touched by the calling thread only.
_AHEAD: dict[str, Future] = {}


def compile_ahead(kernel: Kernel, pool: Executor) -> bool:
    """Start compiling ``kernel`` on ``pool`` unless the cache has it (or cannot take it): its symbolic function
    and C code are made here, in the calling thread, because CasADi's symbolic objects are not thread-safe
    (CasADi releases Python's lock while it works: two threads building expressions corrupt shared reference
    counts), and only the compiler and the cache's files run on the worker; :func:`load_kernel` (in this thread)
    waits for it. True when a compilation was started."""
    if compiler() is None:
        return False
    d, writable = _usable_cache()
    so, record = d / f"{kernel.library}.so", d / f"{kernel.library}.json"
    if not writable or str(so) in _AHEAD or _verified(so, record):
        return False
    f = kernel.build()
    try:
        source = generate_source(f, kernel.reverse)
    except (OSError, RuntimeError):  # left to load_kernel to report
        return False
    sig, name = signature(f), f.name()

    def compile_it() -> None:
        with _building(d, kernel.library, writable):
            if not _verified(so, record):
                compile_source(source, name, sig, d, so, record, kernel.cflags)

    _AHEAD[str(so)] = pool.submit(compile_it)
    return True


@contextlib.contextmanager
def _building(d: Path, name: str, writable: bool):
    """An exclusive advisory lock on ``name`` in the cache folder ``d`` (none where it cannot be taken)."""
    try:
        import fcntl
    except ImportError:  # not a POSIX system
        fcntl = None
    if fcntl is None or not writable:
        yield
        return
    try:
        fd = os.open(d / f".{name}.lock", os.O_RDWR | os.O_CREAT, 0o600)
    except OSError:
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _load_or_build(build, function: str, d: Path, writable: bool, name: str, so: Path, record: Path,
                   cflags: tuple[str, ...] = CFLAGS, reverse: bool = False) -> tuple[cs.Function, bool]:
    if not _verified(so, record):
        f = build()
        if so.exists() or record.exists():
            _note(f"kernel cache: {so.name} does not match its recorded digest; rebuilding it")
        if not writable:
            d = _temporary_cache()
            so, record = d / f"{name}.so", d / f"{name}.json"
            _note(f"kernel cache {cache_dir()} is read-only; compiling {f.name()} into a temporary folder")
        if not _build(f, d, so, record, cflags, reverse):
            return f, False
        if not _verified(so, record):
            raise SolveError(f"{so}: the kernel just built does not match its digest; the cache folder is being "
                             "changed by another process: set POECAL_CACHE to a private folder")
    ext = cs.external(function, str(so))
    try:
        expected = json.loads(record.read_text()).get("signature")
    except (ValueError, OSError):
        expected = None
    if signature(ext) != expected:
        raise SolveError(f"{so}: the cached kernel does not have the expected inputs and outputs; remove the "
                         f"cache folder {d} and run again")
    return ext, True


#: Flags for :func:`compiled_function`'s large generated functions (tens of thousands of operations): gcc's
#: -O2 takes four times as long as -O1 on them (15 s against 4 s for a TALOS balance Jacobian) and runs no faster.
LARGE_CFLAGS = ("-O1",) + CFLAGS[1:]


def function_key(f: cs.Function, reverse: bool, cflags: tuple[str, ...]) -> str:
    """The cache key of :func:`compiled_function`: the function itself (CasADi's serialisation of it: any change
    of what it computes is a new key), whether its reverse derivative is built in, CasADi's version, and how it
    is compiled (compiler, flags, machine)."""
    h = hashlib.sha256(f.serialize().encode())
    h.update(f"{reverse} {cs.__version__} {platform.machine()} {cpu_identity()} {compiler() or ''} "
             f"{' '.join(cflags)}".encode())
    return h.hexdigest()[:24]


def function_kernel(f: cs.Function, reverse: bool = False) -> Kernel:
    """``f`` (a CasADi function of numbers) as a :class:`Kernel` keyed by :func:`function_key`."""
    return Kernel(lambda: f, f.name(), function_key(f, reverse, LARGE_CFLAGS), LARGE_CFLAGS, reverse)


def compiled_function(f: cs.Function, reverse: bool = False) -> cs.Function:
    """``f`` (a CasADi function of numbers, such as a planner's constraint Jacobian) compiled through the kernel
    cache (:func:`load_kernel`, keyed by :func:`function_key`), so that it runs as C (10-20x faster than CasADi's
    virtual machine on large expressions); ``f`` itself when no compiler works. ``reverse``: the compiled
    function can be differentiated once in reverse mode (an objective's gradient)."""
    return function_kernel(f, reverse).load()[0]


def compiled_functions(fs, reverse=()) -> list[cs.Function]:
    """:func:`compiled_function` of each of ``fs`` (``reverse``: the indices to build with their reverse
    derivative), the compilers two at a time when the machine has the cores (:func:`compile_ahead`: the C
    code is generated here, one function after the other)."""
    kernels = [function_kernel(f, i in reverse) for i, f in enumerate(fs)]
    with ThreadPoolExecutor(max_workers=max(1, min(len(kernels), os.cpu_count() or 1, 2))) as pool:
        for k in kernels:
            compile_ahead(k, pool)
        return [k.load()[0] for k in kernels]
