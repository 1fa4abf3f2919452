"""The dataset's record on disk: ``manifest.jsonl``, one JSON line per finished (or failed) sample.

The manifest, not Dask, says what is done: a line is appended (flushed and fsynced) only after the
sample's folder is complete and renamed into place, so a client killed at any moment leaves every
recorded sample valid. A line cut short by a kill is ignored on reading and dropped by
:meth:`Manifest.compact`, which also keeps only the last record of each sample (no duplicates).

Record keys: ``id``, ``index``, ``seed`` (the simulator's), ``status`` ("done" | "failed"), ``files``
(name -> sha256 hex digest of every file of the sample folder), ``timings`` (seconds), ``worker``,
``error`` (failed only), ``finished_utc``.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Iterator

from em3d_core.errors import InputError
from em3d_core.io import atomic_path, not_utf8

MANIFEST_NAME = "manifest.jsonl"


def sha256_file(path: str | Path, *, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def folder_checksums(folder: str | Path) -> dict[str, str]:
    """SHA-256 of every regular file under ``folder``, keyed by its relative POSIX path, sorted."""
    folder = Path(folder)
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    return {p.relative_to(folder).as_posix(): sha256_file(p) for p in files}


def fsync_tree(folder: str | Path) -> None:
    """Flush every file under ``folder`` and the folder entries themselves to stable storage."""
    folder = Path(folder)
    for p in sorted(folder.rglob("*"), reverse=True):
        fsync_path(p)
    fsync_path(folder)


def fsync_path(path: str | Path) -> None:
    """Flush one file's (or one folder's entries') data to stable storage."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Manifest:
    """Append-only JSON-lines record of a dataset's samples (one writer: the client).

    Parameters
    ----------
    root : path of the dataset folder; the manifest is ``root/manifest.jsonl``.
    """

    def __init__(self, root: str | Path):
        self.path = Path(root) / MANIFEST_NAME

    def lines(self) -> Iterator[dict[str, Any]]:
        """Every well-formed record in file order (a torn line, or one that is not a record, is skipped).

        Raises
        ------
        InputError : a line that is not UTF-8 (records are ASCII, so even a torn one is): the file is
            not this dataset's record; nothing is dropped from it.
        """
        if not self.path.is_file():
            return
        with open(self.path, "rb") as fh:
            for number, raw in enumerate(fh, start=1):
                try:
                    line = raw.decode("utf-8")
                except UnicodeDecodeError as exc:
                    raise InputError(not_utf8(exc), path=self.path, field=f"line {number}") from None
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(rec, dict) and isinstance(rec.get("id"), str) and "status" in rec:
                    yield rec

    def records(self) -> dict[str, dict[str, Any]]:
        """The last record of each sample id."""
        return {rec["id"]: rec for rec in self.lines()}

    def append(self, record: dict[str, Any]) -> None:
        """Append one record as a line, then flush and fsync so that it survives a kill."""
        text = json.dumps(record, sort_keys=True, allow_nan=False) + "\n"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())

    def compact(self, keep: dict[str, dict[str, Any]] | None = None) -> None:
        """Rewrite the manifest atomically with one record per id (``keep``, default the last ones)."""
        recs = self.records() if keep is None else keep
        text = "".join(json.dumps(recs[k], sort_keys=True, allow_nan=False) + "\n"
                       for k in sorted(recs, key=lambda k: (recs[k].get("index", 0), k)))
        with atomic_path(self.path) as tmp:
            with open(tmp, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
