"""Speed benchmarks of every area: ``python -m benchmark.speed [AREA ...]`` (``make bench``).

Each module of this package is one area and runs alone as ``python -m benchmark.speed.<area>``:

============  =================================================================================
``cli``       the whole ``em3d reconstruct`` process on a full frame, split into imports, read,
              reconstruct, write and figures
``cue``       the likelihood depth cue on a full frame (2009 windows), 1 thread and one per core
``dataset``   ``em3d dataset generate`` throughput, samples per minute with 1 and 2 workers
``polarimetry``  a full frame's polarimetry, every demosaicking method, time and accuracy
``psf``       the em3d-prototype PSF stack, cold and from the cache
``reconstruct``  one full 2448 x 2048 frame end to end, per stage, and peak memory
``simulate``  render against imaging + sensor, and full-frame imaging
============  =================================================================================

``python -m benchmark.speed`` runs ``main()`` of every area (or of the areas named), in name order,
each in this process, and prints their numbers under a header; an area that fails is reported and the
others still run. Exit status 1 when any failed.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent


def speed_modules(only: list[str] | None = None, *, folder: Path = HERE) -> list[Path]:
    """The area modules (``<area>.py``) of ``folder`` (filtered by ``only`` areas), in name order;
    ``__init__.py``, ``__main__.py`` and other ``_``-prefixed files are not areas."""
    files = sorted(f for f in folder.glob("*.py") if not f.stem.startswith("_"))
    if only:
        files = [f for f in files if f.stem in only]
    return files


def _load(path: Path):
    if path.parent == HERE:
        return importlib.import_module(f"{__name__}.{path.stem}")
    spec = importlib.util.spec_from_file_location(f"{__name__}.{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv: list[str] | None = None, *, folder: Path = HERE) -> int:
    """Run the speed benchmarks; 0 when all ran, 1 when one failed or none matched the areas asked."""
    ap = argparse.ArgumentParser(prog="python -m benchmark.speed", description=__doc__.splitlines()[0])
    ap.add_argument("areas", nargs="*", help="only these areas (e.g. psf reconstruct)")
    args = ap.parse_args(argv)
    mods = speed_modules(args.areas, folder=folder)
    if not mods:
        print(f"no speed benchmark in {folder}" + (f" for {args.areas}" if args.areas else ""))
        return 1 if args.areas else 0
    failed = []
    for path in mods:
        name = path.stem
        print(f"=== {name} ===", flush=True)
        t0 = time.perf_counter()
        try:
            result = _load(path).main()
            if isinstance(result, dict):
                for k, v in result.items():
                    print(f"  {k}: {v}")
        except SystemExit as exc:          # a main() that ends with sys.exit(code)
            if exc.code not in (0, None):
                failed.append(name)
                print(f"  exited with status {exc.code}")
        except Exception:
            failed.append(name)
            traceback.print_exc(file=sys.stdout)
        print(f"=== {name}: {time.perf_counter() - t0:.1f} s ===\n", flush=True)
    print(f"{len(mods) - len(failed)}/{len(mods)} speed benchmarks ran" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0
