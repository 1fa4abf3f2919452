"""File I/O at the edges: raw frames, EXR channel sets, JSON, atomic writes.

Everything that touches the disk for the core lives here; numerics elsewhere take and return arrays.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from em3d_core.errors import InputError, OutputExistsError


# --------------------------------------------------------------------------------------------- atomic
@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the block succeeds.

    The temporary keeps the final suffix (writers pick the format from it). On an exception the
    temporary is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = _new_file_beside(path)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def _new_file_beside(path: Path) -> Path:
    """Create an empty, uniquely named ``.<stem>.<random>.tmp<suffix>`` beside ``path`` and return it.

    Created with mode 0666 less the process's umask (0644 under the usual 022), like any file the
    user makes, and so kept by the rename; ``tempfile.mkstemp`` would make it 0600.
    """
    for _ in range(100):
        tmp = path.parent / f".{path.stem}.{os.urandom(6).hex()}.tmp{path.suffix}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return tmp
    raise FileExistsError(f"no free temporary name beside {path}")  # pragma: no cover


def prepare_out_dir(out: str | Path, names: list[str], *, force: bool) -> Path:
    """Create ``out`` and refuse, unless ``force``, when any of ``names`` already exists in it.

    A folder that cannot be made (a file on its path, no permission, a read-only or virtual file
    system) is an InputError naming it. The hidden temporaries a killed run left beside ``names``
    (:func:`atomic_path`'s ``.<stem>.<random>.tmp<suffix>``, also inside a folder among ``names``) are
    removed.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a directory", path=out)
    existing = [n for n in names if (out / n).exists()]
    if existing and not force:
        raise OutputExistsError(
            f"would overwrite {', '.join(existing)}; pass --force to replace them", path=out
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output folder ({exc.strerror or exc})", path=out) from None
    remove_stale_temporaries(out, names)
    return out


#: :func:`atomic_path`'s temporaries: ``.<stem>.<12 hex digits>.tmp<suffix>``
_TEMPORARY_RE = re.compile(r"^\.(?P<stem>.*)\.[0-9a-f]{12}\.tmp(?P<suffix>.*)$")


def remove_stale_temporaries(out: Path, names: list[str]) -> list[Path]:
    """Remove the temporaries of :func:`atomic_path` that a killed run left for ``names`` in ``out``
    (a temporary of one of the files, or any temporary inside one of the folders); return them.

    Only a killed process leaves one (an exception removes its own), so on the next run into the
    folder they are debris. Another command running into the same folder at the same time would lose
    its temporaries: one command per output folder at a time.
    """
    removed = []
    wanted = set(names)
    folders = [out] + [out / n for n in names if (out / n).is_dir()]
    for folder in folders:
        for p in folder.iterdir():
            m = _TEMPORARY_RE.match(p.name)
            if m is None or not p.is_file():
                continue
            if folder != out or m["stem"] + m["suffix"] in wanted:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                removed.append(p)
    return removed


def incomplete_marker(kind: str) -> str:
    """The name of the file that marks an output folder whose ``em3d KIND`` run has not finished."""
    return f"INCOMPLETE-{kind}.txt"


def check_complete(folder: str | Path, kind: str) -> None:
    """Refuse a folder whose ``em3d KIND`` outputs are incomplete (its run was interrupted)."""
    folder = Path(folder)
    if (folder / incomplete_marker(kind)).exists():
        raise InputError(f"holds an incomplete set of `em3d {kind}` outputs ({incomplete_marker(kind)}: its run "
                         f"was interrupted); rerun `em3d {kind}` into it", path=folder)


@contextlib.contextmanager
def output_set(out: str | Path, names: list[str], *, force: bool, kind: str,
               stale: tuple[str, ...] = ()) -> Iterator[Path]:
    """An output folder whose set of files is whole, or marked incomplete.

    Yields ``out`` (made by :func:`prepare_out_dir`; existing ``names`` or ``stale`` need ``force``)
    with a marker file :func:`incomplete_marker` in it, written before the block and removed when the
    block succeeds: a folder holding it is an interrupted run's, which readers refuse
    (:func:`check_complete`) and a rerun replaces without ``--force`` (saying so). When the block
    succeeds, the files of ``names`` (and those inside folders among ``names``, e.g. ``figures/``) and
    of ``stale`` (outputs of other commands made from the old set, e.g. ``metrics.json``) that the
    block did not write are removed: ``--force`` replaces the whole set. Nothing else in ``out`` is
    touched. Where the block fails before writing anything, the marker goes again (and ``out`` too
    when it was made here and is empty): the folder is as it was (a marked folder stays marked).
    """
    import warnings

    out = Path(out)
    marker = out / incomplete_marker(kind)
    incomplete = marker.is_file()
    if incomplete:
        warnings.warn(f"{out}: holds an incomplete set of `em3d {kind}` outputs (an interrupted run); "
                      f"replacing it", RuntimeWarning, stacklevel=3)
    created = not out.exists()
    tracked = list(names) + list(stale)
    prepare_out_dir(out, tracked, force=force or incomplete)
    before = _file_states(out, tracked)
    with atomic_path(marker) as tmp:
        tmp.write_text(f"`em3d {kind}` is writing this folder's outputs ({', '.join(names)}), or was "
                       f"interrupted doing so: rerun it to replace them.\n")
    try:
        yield out
    except BaseException:
        if not incomplete and _file_states(out, tracked) == before:   # nothing written
            marker.unlink(missing_ok=True)
            if created:
                with contextlib.suppress(OSError):
                    out.rmdir()
        raise
    after = _file_states(out, tracked)
    for rel, state in before.items():
        if after.get(rel) == state:                  # the old set's file, not rewritten: stale
            (out / rel).unlink(missing_ok=True)
    for n in names:
        if (out / n).is_dir() and not any((out / n).iterdir()):
            (out / n).rmdir()
    marker.unlink(missing_ok=True)


def _file_states(out: Path, names: list[str]) -> dict[str, tuple[int, int, int]]:
    """(inode, size, mtime) of every file of ``names`` in ``out`` (files inside folders among them
    too), keyed by the path relative to ``out``: an atomic rewrite gives a file a new inode."""
    states = {}
    for n in names:
        p = out / n
        files = [q for q in p.rglob("*") if q.is_file()] if p.is_dir() else [p] if p.is_file() else []
        for q in files:
            st = q.stat()
            states[str(q.relative_to(out))] = (st.st_ino, st.st_size, st.st_mtime_ns)
    return states


def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as indented, key-sorted JSON, atomically (NaN becomes null)."""
    text = json.dumps(_jsonable(data), indent=2, sort_keys=True, allow_nan=False) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _read_parsed(path: str | Path, parse, error: type[Exception], describe, *, what: str = "file") -> Any:
    """``parse(text of path)``; a missing or unreadable file, bytes that are not UTF-8, or ``error`` from
    the parser raise InputError naming the file (``describe(exc)`` says what is wrong; ``what`` names
    the kind of file in "no such ...")."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"no such {what}", path=path)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(not_utf8(exc), path=path) from None
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror or exc})", path=path) from None
    try:
        return parse(text)
    except error as exc:
        raise InputError(describe(exc), path=path) from None


def not_utf8(exc: UnicodeDecodeError) -> str:
    """One line saying where bytes that should be UTF-8 text are not."""
    return f"not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start})"


def read_json(path: str | Path, *, what: str = "file") -> Any:
    """Parse a JSON file; a missing, unreadable or malformed file raises InputError naming it."""
    return _read_parsed(path, json.loads, json.JSONDecodeError,
                        lambda exc: f"not valid JSON ({exc.msg}, line {exc.lineno})", what=what)


def read_toml(path: str | Path, *, what: str = "file") -> dict[str, Any]:
    """Parse a TOML file; a missing, unreadable or malformed file raises InputError naming it."""
    import tomllib

    return _read_parsed(path, tomllib.loads, tomllib.TOMLDecodeError, lambda exc: f"not valid TOML ({exc})",
                        what=what)


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    return x


# ------------------------------------------------------------------------------------------ raw frames
def read_raw(path: str | Path) -> np.ndarray:
    """Read a single-channel raw mosaic frame (16-bit or 8-bit PNG or TIFF, or .npy).

    Returns
    -------
    raw : (H, W) ndarray of uint16 (or uint8 for 8-bit frames), ADC counts, unscaled.

    Raises
    ------
    InputError
        Missing file, unreadable image, colour image, float data with NaN, odd width or height.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", path=path)
    try:
        img = np.load(path) if path.suffix == ".npy" else read_image(path)
    except Exception as exc:  # imageio raises many types; the user needs one line
        raise InputError(unreadable_image(exc), path=path) from None
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[-1] in (3, 4):
        raise InputError(
            f"is a colour image ({img.shape[-1]} channels); a raw polarization mosaic has one", path=path
        )
    if img.ndim != 2:
        raise InputError(f"expected a 2-D single-channel mosaic, got shape {img.shape}", path=path)
    if img.dtype.kind == "f":
        if not np.all(np.isfinite(img)):
            raise InputError("contains NaN or infinite values", path=path)
        if img.min() < 0:
            raise InputError("contains negative values; raw counts are non-negative", path=path)
    elif img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"unsupported sample type {img.dtype}; expected 8- or 16-bit counts", path=path)
    h, w = img.shape
    if h % 2 or w % 2:
        raise InputError(f"width and height must be even for a 2x2 polarizer mosaic, got {w}x{h}", path=path)
    return img


def unreadable_image(exc: Exception) -> str:
    """One line saying why an image could not be read (imageio's messages run over several lines)."""
    lines = str(exc).strip().splitlines()
    return f"cannot read image ({type(exc).__name__}: {lines[0] if lines else 'no detail'})"


#: Pillow modes read by Pillow directly: single-channel 16-bit (native order) and 8-bit greyscale
_PILLOW_DIRECT_MODES = ("I;16", "L")


def read_image(path: str | Path) -> np.ndarray:
    """The pixels of an image file as imageio's ``imread`` returns them, for any format it reads.

    Single-image greyscale PNGs of 16 or 8 bits (the raw frames) are decoded by Pillow directly:
    the same array, without imageio's plugin search and its ~0.1 s import. Everything else goes
    through imageio, whose warnings about its plugins are not the user's (a damaged file is reported
    by the exception alone).
    """
    from PIL import Image

    path = Path(path)
    if path.suffix.lower() == ".png":
        try:
            with Image.open(path) as im:
                if im.format == "PNG" and im.mode in _PILLOW_DIRECT_MODES and getattr(im, "n_frames", 1) == 1:
                    return np.asarray(im)
        except (OSError, SyntaxError, ValueError):   # not a PNG, or a damaged one: imageio reads or rejects it
            pass
    import warnings

    import imageio.v3 as iio

    with warnings.catch_warnings():     # imageio's plugin search warns about its own plugins (DICOM)
        warnings.simplefilter("ignore")
        return iio.imread(path)


def write_raw_png(path: str | Path, raw: np.ndarray) -> None:
    """Write ``raw`` (uint16 counts) as a 16-bit greyscale PNG, atomically and deterministically."""
    import imageio.v3 as iio

    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"raw must be a 2-D uint16 array, got {raw.dtype} {raw.shape}")
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, raw, extension=".png")


# ------------------------------------------------------------------------------------------------ EXR
#: lossless EXR compressions every OpenEXR reader (1.x onwards) knows: name -> OpenEXR's constant
EXR_COMPRESSIONS = {"none": "NO_COMPRESSION", "rle": "RLE_COMPRESSION", "zips": "ZIPS_COMPRESSION",
                    "zip": "ZIP_COMPRESSION", "piz": "PIZ_COMPRESSION"}


def write_exr(path: str | Path, channels: Mapping[str, np.ndarray], *,
              attributes: Mapping[str, str] | None = None, compression: str = "zip") -> None:
    """Write float32 channels (each (H, W)) to a scanline EXR, atomically.

    ``compression`` is one of :data:`EXR_COMPRESSIONS`, all lossless (the float32 bits read back
    unchanged). "zip" (the default) makes files ~40 % smaller; "none" writes ~4x faster (0.08 s
    against 0.32 s for a pair of 1224 x 1024 files of 3 channels each, on the project's machines).
    ``attributes`` become string header attributes (e.g. the JSON of the settings that made the file).
    """
    import OpenEXR

    if compression not in EXR_COMPRESSIONS:
        raise ValueError(f"compression must be one of {', '.join(EXR_COMPRESSIONS)}, got {compression!r}")

    chans = {}
    shape = None
    for name, arr in channels.items():
        a = np.ascontiguousarray(arr, dtype=np.float32)
        if a.ndim != 2:
            raise ValueError(f"channel {name!r} must be 2-D, got shape {a.shape}")
        if shape is not None and a.shape != shape:
            raise ValueError(f"channel {name!r} has shape {a.shape}, others {shape}")
        shape = a.shape
        chans[name] = a
    header: dict[str, Any] = {"compression": getattr(OpenEXR, EXR_COMPRESSIONS[compression]),
                              "type": OpenEXR.scanlineimage}
    for k, v in (attributes or {}).items():
        header[k] = str(v)
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, chans) as f:
            f.write(str(tmp))


def read_exr(path: str | Path, *, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read every channel of an EXR file as float32 (H, W) arrays keyed by channel name."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", path=path)
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            out = {k: np.asarray(v.pixels, dtype=np.float32) for k, v in f.channels().items()}
    except Exception as exc:
        raise InputError(f"cannot read EXR ({exc})", path=path) from None
    missing = [c for c in required if c not in out]
    if missing:
        raise InputError(f"missing channel(s) {', '.join(missing)}", path=path)
    return out


def read_exr_attributes(path: str | Path) -> dict[str, Any]:
    """Header attributes of an EXR file."""
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        return dict(f.header())


# ------------------------------------------------------------------------------- point-source frames
#: a distance in a file name: a number and its unit, not followed by a letter (``z_0.650m``, ``650mm``)
_DISTANCE_RE = r"(?<![0-9.])([0-9]+(?:\.[0-9]+)?|\.[0-9]+)\s*(mm|cm|m)(?![a-z])"
_UNIT_M = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


def distance_from_name(name: str) -> float | None:
    """The distance (m) written in a file name (``z_0.650m.png``, ``650mm.png``, ``65cm.png``), or None
    when the name holds no distance or more than one."""
    import re

    found = re.findall(_DISTANCE_RE, Path(name).stem, flags=re.IGNORECASE)
    if len(found) != 1:
        return None
    value, unit = found[0]
    return float(value) * _UNIT_M[unit.lower()]


def psf_frame_distances(folder: str | Path) -> list[tuple[Path, float]]:
    """The point-source frames of ``folder`` and their distances (m): one PNG per distance.

    The distances come from a CSV in the folder (the only ``*.csv``; header ``file,depth_m``) when there
    is one, else from each file name (:func:`distance_from_name`).

    Raises
    ------
    InputError
        No such folder, no PNG in it, more than one CSV, a CSV without the columns or with a bad row
        (unknown file, not a positive number), a PNG the CSV does not list, a name without a distance.
    """
    import csv

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("no such folder", path=folder)
    pngs = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".png" and p.is_file())
    if not pngs:
        raise InputError("holds no PNG frames (one point-source frame per distance)", path=folder)
    csvs = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".csv" and p.is_file())
    if len(csvs) > 1:
        raise InputError(f"holds {len(csvs)} CSV files ({', '.join(p.name for p in csvs)}); keep the one "
                         "with columns file,depth_m", path=folder)
    if not csvs:
        out = []
        for p in pngs:
            z = distance_from_name(p.name)
            if z is None:
                raise InputError("no distance in the file name (e.g. z_0.650m.png or 650mm.png) and no CSV "
                                 "(file,depth_m) in the folder", path=p)
            out.append((p, z))
        return out
    table = csvs[0]
    try:
        text = table.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(not_utf8(exc), path=table) from None
    rows = list(csv.DictReader(text.splitlines()))
    fields = {(k or "").strip() for k in (rows[0].keys() if rows else [])}
    if not {"file", "depth_m"} <= fields:
        raise InputError("needs the columns file,depth_m", path=table, field="header")
    depths: dict[str, float] = {}
    for line, row in enumerate(rows, start=2):
        row = {(k or "").strip(): (v or "").strip() for k, v in row.items()}
        name = row["file"]
        if not (folder / name).is_file():
            raise InputError(f"no such file {name!r} in {folder}", path=table, field=f"line {line}: file")
        try:
            z = float(row["depth_m"])
        except ValueError:
            z = float("nan")
        if not (np.isfinite(z) and z > 0):
            raise InputError(f"depth_m must be a positive number of metres, got {row['depth_m']!r}", path=table,
                             field=f"line {line}: depth_m")
        if name in depths:
            raise InputError(f"{name!r} is listed twice", path=table, field=f"line {line}: file")
        depths[name] = z
    missing = [p.name for p in pngs if p.name not in depths]
    if missing:
        raise InputError(f"does not list {', '.join(missing)}; add a row per frame or move the file out",
                         path=table)
    return [(folder / name, z) for name, z in sorted(depths.items())]
