"""Speed benchmarks of every area: ``python -m benchmark.speed`` (``make bench``).

Runs ``main()`` of every ``benchmark/speed_*.py`` (each area writes its own: the ``em3d reconstruct``
command, datasets, polarimetry, PSF, reconstruction, simulation), in name order, each in this
process, and prints their numbers under a header; a module that fails is reported and the others
still run. Exit status 1 when any failed.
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
    """The ``speed_<area>.py`` files of ``folder`` (filtered by ``only`` areas), in name order."""
    files = sorted(folder.glob("speed_*.py"))
    if only:
        files = [f for f in files if f.stem.removeprefix("speed_") in only or f.stem in only]
    return files


def _load(path: Path):
    name = f"benchmark.{path.stem}"
    if path.parent == HERE:
        return importlib.import_module(name)
    spec = importlib.util.spec_from_file_location(name, path)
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
        print("no benchmark/speed_*.py found" + (f" for {args.areas}" if args.areas else ""))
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


if __name__ == "__main__":
    sys.exit(main())
