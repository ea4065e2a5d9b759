"""The result folder: its file names, its one writer and its one reader.

A result folder describes one run. :func:`writing` checks the destination before any work is done (not a
file, not a dangling link, not the folder of the inputs, no files poecal did not write), collects the
files in a staging folder and swaps it in as a whole (:func:`poecal.files.staged_folder`): after a failure
or a kill the folder holds the complete old result or the complete new one. ``manifest.json`` lists every
file of the result with its SHA-256; what is written into the folder later (``poecal report``, ``poecal
codegen --out RESULT/c``) is recorded there as derived, and replaced with the folder by the next run.

:func:`read` gives a :class:`ResultFolder`; ``report``, ``codegen``, ``validate`` and ``monitor`` read
through it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import numpy as np

from .. import __version__, files
from ..errors import render
from ..errors import InputError

__all__ = ["MANIFEST", "SUMMARY", "CALIBRATED_URDF", "NOMINAL_URDF", "REPORT", "TABLES", "REQUIRED", "KINDS",
           "check_destination", "Writer", "writing", "json_default", "rendered", "register_derived", "ResultFolder", "read"]

MANIFEST = "manifest.json"
SUMMARY = "summary.json"
CALIBRATED_URDF = "calibrated.urdf"
NOMINAL_URDF = "nominal.urdf"  # a copy of the input URDF: the folder is self-contained
REPORT = "report.html"
#: Tables: name -> file. Which a result has depends on its kind (walking, tracker).
TABLES = {
    "parameters": "parameters.parquet",
    "directions": "directions.parquet",
    "pairs": "pairs.parquet",
    "history": "history.parquet",
    "frames": "frames.parquet",
    "singular_values": "singular_values.parquet",
    "clock_offset": "clock_offset.parquet",
    "measurements": "measurements.parquet",
    "frames_fitted": "frames_fitted.parquet",
    "evaluation": "evaluation.parquet",
    "validation": "validation.parquet",
}
#: Every result has these.
REQUIRED = (SUMMARY, CALIBRATED_URDF, TABLES["parameters"], TABLES["history"])


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _entries(folder: Path) -> list[str]:
    """Top-level entries of a folder, staging leftovers and per-file temporaries excluded."""
    return sorted(p.name for p in folder.iterdir() if not (p.name.startswith(".") and p.name.endswith(".tmp")))


def _manifest(folder: Path) -> dict | None:
    m = folder / MANIFEST
    if not m.is_file():
        return None
    try:
        d = json.loads(m.read_text(encoding="utf-8"))
    except (ValueError, OSError, UnicodeDecodeError):
        return None
    return d if isinstance(d, dict) and isinstance(d.get("files"), dict) else None


#: What each kind of poecal folder is, in the words of an error that refuses to replace it.
KINDS = {"walking": "walking calibration result", "tracker": "tracker calibration result",
         "simulation": "simulated walk", "plan": "excitation plan", "monitor": "monitor result",
         "c": "generated C sources", "validation": "validation"}


def check_destination(out: str | os.PathLike, inputs: Iterable[str | os.PathLike] = (),
                      kind: str | None = None) -> Path:
    """The result folder ``out`` resolved, or a one-line error if writing a result there would be wrong; with
    ``kind``, a poecal folder of another kind is refused too (codegen over a calibration, a calibration over a
    simulation: the manifest says what the folder holds)."""
    out = Path(out)
    if out.is_symlink() and not out.exists():
        raise InputError(f"{out}: is a symbolic link to {os.readlink(out)}, which does not exist; give a folder")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: is a file, not a folder; give a new or poecal result folder")
    resolved = out.resolve()
    for p in inputs:
        if p is None:
            continue
        src = Path(p).resolve()
        if src == resolved or resolved in src.parents:
            raise InputError(f"{out}: holds the input {p}; a result replaces its folder as a whole, so write it "
                             "to another folder")
    if resolved.exists():
        entries = [e for e in _entries(resolved) if not e.startswith(f".{resolved.name}{files.STAGING}")]
        if entries:
            m = _manifest(resolved)
            if m is None:
                raise InputError(f"{out}: is not empty and is not a poecal result folder ({', '.join(entries[:4])}"
                                 f"{' ...' if len(entries) > 4 else ''}); give a new or empty folder")
            held = m.get("kind")
            if kind is not None and isinstance(held, str) and held != kind:
                raise InputError(f"{out}: holds a poecal {KINDS.get(held, held)}; writing the "
                                 f"{KINDS.get(kind, kind)} there would replace it: give another folder")
            known = set(m.get("entries", [])) | set(m["files"]) | set(m.get("derived", [])) | {MANIFEST}
            foreign = [e for e in entries if e not in known]
            if foreign:
                raise InputError(f"{out}: holds files this result did not write ({', '.join(foreign[:4])}); "
                                 "move them, or give another folder (a result replaces its folder as a whole)")
    parent = resolved.parent
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{out}: cannot write in {parent}; give a folder you can write")
    return resolved


@dataclass
class Writer:
    """Collects one result in a staging folder (see :func:`writing`)."""

    folder: Path  # the staging folder: write here, never to the destination
    kind: str
    written: list = field(default_factory=list)
    derived: list = field(default_factory=list)  # rendered from the rest (the report): not checked on reading

    def path(self, name: str) -> Path:
        """The staged path of a file or folder ``name`` (recorded in the manifest)."""
        if name not in self.written:
            self.written.append(name)
        return self.folder / name

    def table(self, name: str, columns, metadata: dict | None = None) -> Path:
        p = self.path(TABLES[name])
        files.write_table(p, columns, metadata)
        return p

    def json(self, name: str, data: Mapping) -> Path:
        """``data`` as JSON, its messages' option marks written as keywords (``sigma_trans_m``, not a mark only
        poecal's own renderers read)."""
        p = self.path(name)
        files.write_text(p, json.dumps(rendered(data), indent=1, default=json_default, allow_nan=True))
        return p

    def text(self, name: str, text: str) -> Path:
        p = self.path(name)
        files.write_text(p, text)
        return p

    def finish(self) -> None:
        entries = {}
        for name in self.written:
            p = self.folder / name
            if p.is_dir():
                for sub in sorted(q for q in p.rglob("*") if q.is_file()):
                    entries[str(sub.relative_to(self.folder))] = _sha256(sub)
            elif p.exists():
                entries[name] = _sha256(p)
        top = sorted({e.split("/", 1)[0] for e in entries})
        derived = [d for d in dict.fromkeys(self.derived) if (self.folder / d).exists()]
        files.write_text(self.folder / MANIFEST, json.dumps(
            {"poecal": __version__, "kind": self.kind, "entries": top, "files": entries, "derived": derived},
            indent=1))


@contextlib.contextmanager
def writing(out: str | os.PathLike, kind: str, inputs: Iterable = ()) -> Iterator[Writer]:
    """Write one result into ``out`` all-or-nothing: check the destination, yield a :class:`Writer` on a
    staging folder, and swap it in when the block completes (nothing changes when it raises)."""
    dest = check_destination(out, inputs, kind)
    with files.staged_folder(dest) as stage:
        w = Writer(stage, kind)
        yield w
        w.finish()


def rendered(data):
    """``data`` (dicts, lists, tuples, strings, numbers) with every string's option marks rendered
    (:func:`poecal.errors.render`)."""
    if isinstance(data, str):
        return render(data)
    if isinstance(data, Mapping):
        return {k: rendered(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [rendered(v) for v in data]
    return data


def json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


def register_derived(folder: str | os.PathLike, names: Iterable[str]) -> None:
    """Record files or folders written into a result folder after its run (report, generated C)."""
    folder = Path(folder)
    m = _manifest(folder)
    if m is None:
        return
    derived = list(dict.fromkeys(list(m.get("derived", [])) + [n.split("/", 1)[0] for n in names]))
    m["derived"] = [d for d in derived if d not in m["files"] and d not in m.get("entries", [])]
    files.write_text(folder / MANIFEST, json.dumps(m, indent=1))


# ----------------------------------------------------------------------------------------------------------------
# reading


@dataclass(frozen=True, eq=False)
class ResultFolder:
    """A result folder as written by poecal: its summary, tables and models."""

    folder: Path
    summary: dict
    manifest: dict

    @property
    def kind(self) -> str:
        return self.manifest.get("kind", "walking")

    def has(self, table: str) -> bool:
        return (self.folder / TABLES[table]).is_file()

    def table(self, name: str):
        """A table as a pandas DataFrame."""
        import pandas as pd

        p = self.folder / TABLES[name]
        if not p.is_file():
            raise InputError(f"{self.folder}: has no {p.name}; it was written by another kind of run")
        return pd.read_parquet(p)

    def columns(self, name: str) -> dict[str, np.ndarray]:
        """A table as numpy columns (no pandas)."""
        import pyarrow.parquet as pq

        p = self.folder / TABLES[name]
        if not p.is_file():
            raise InputError(f"{self.folder}: has no {p.name}; it was written by another kind of run")
        t = pq.ParquetFile(p).read()  # read_table's dataset layer imports pandas (0.3-0.5 s); the file does not
        return {c: files.numpy_values(t.column(c)) for c in t.column_names}

    def robot_spec(self, which: str = "calibrated"):
        """The robot setup of the run on the calibrated (or the nominal) URDF of the folder."""
        from ..geometry.robot import RobotSpec

        robot = self.summary.get("robot")
        if not robot:
            raise InputError(f"{self.folder / SUMMARY}: names no robot; it was written by an older poecal, "
                             "run the calibration again")
        d = dict(robot)
        d["urdf"] = str(self.folder / (CALIBRATED_URDF if which == "calibrated" else NOMINAL_URDF))
        d.pop("source_urdf", None)
        return RobotSpec.from_json(d, str(self.folder / SUMMARY))


def read(folder: str | os.PathLike, verify: bool = True) -> ResultFolder:
    """Read a result folder; a folder that is not one, or whose files do not match its manifest, is an error."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a poecal result folder (no such folder); run poecal calibrate first")
    m = _manifest(folder)
    missing = [n for n in REQUIRED if not (folder / n).exists()]
    if m is None or missing:
        what = f"missing {', '.join(missing)}" if missing else f"no {MANIFEST}"
        raise InputError(f"{folder}: not a poecal result folder ({what}); run poecal calibrate or poecal demo first")
    if verify:
        for name, digest in m["files"].items():
            p = folder / name
            if not p.is_file() or _sha256(p) != digest:
                raise InputError(f"{p}: does not match the result's manifest (changed or missing since the run); "
                                 "run the calibration again")
    try:
        summary = json.loads((folder / SUMMARY).read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{folder / SUMMARY}: unreadable ({e}); run the calibration again") from None
    return ResultFolder(folder, summary, m)
