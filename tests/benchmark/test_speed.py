"""benchmark.speed runs every area module's main() and reports failures without stopping."""
from __future__ import annotations

from benchmark.speed import HERE, main, speed_modules


def test_speed_runs_every_module_and_reports_failures(tmp_path, capsys):
    (tmp_path / "__init__.py").write_text("raise RuntimeError('not an area')\n")
    (tmp_path / "__main__.py").write_text("raise RuntimeError('not an area')\n")
    (tmp_path / "alpha.py").write_text("def main():\n    print('alpha 1.5 ms')\n    return {'frames_per_s': 42}\n")
    (tmp_path / "beta.py").write_text("def main():\n    raise RuntimeError('beta broke')\n")
    (tmp_path / "gamma.py").write_text("def main():\n    print('gamma 3 s')\n")
    assert [p.stem for p in speed_modules(folder=tmp_path)] == ["alpha", "beta", "gamma"]
    assert main([], folder=tmp_path) == 1
    out = capsys.readouterr().out
    assert "alpha 1.5 ms" in out and "frames_per_s: 42" in out and "gamma 3 s" in out
    assert "beta broke" in out and "failed: beta" in out and "not an area" not in out
    assert main(["alpha", "gamma"], folder=tmp_path) == 0
    assert main(["nothing"], folder=tmp_path) == 1


def test_the_package_holds_every_area_and_each_parses_its_own_argv(capsys):
    """The areas of benchmark/speed/ are its modules (``python -m benchmark.speed.<area>``), and each
    main() takes the argv it is given."""
    import importlib

    import pytest

    areas = [p.stem for p in speed_modules()]
    assert {"cue", "dataset", "polarimetry", "psf", "reconstruct", "simulate"} <= set(areas), areas
    assert speed_modules(["psf"]) == [HERE / "psf.py"]
    for area in areas:
        mod = importlib.import_module(f"benchmark.speed.{area}")
        with pytest.raises(SystemExit) as exc:
            mod.main(["--help"])
        assert exc.value.code == 0, area
        assert "usage:" in capsys.readouterr().out, area
