"""Material identification from the surface index (em3d_core.material_id): the shipped library, the
tolerance and explicit ranges, nearest-ior tie breaking and "unknown"."""
from __future__ import annotations

import tomllib

import pytest

from em3d_core.material_id import MATERIALS_PATH, MaterialEntry, identify_material, load_materials


def test_table_is_the_shipped_file_read_independently():
    """Every library entry with a numeric ior, in file order, with ior +- tolerance as its range (the
    shipped file gives no ns_range, so the tolerance applies to all)."""
    raw = tomllib.loads(MATERIALS_PATH.read_text())
    want = [(k, float(v["ior"])) for k, v in raw.items() if isinstance(v.get("ior"), (int, float))]
    table = load_materials(tolerance=0.02)
    assert [(m.name, m.ior) for m in table] == want
    assert {"ceramic", "glass", "iron", "plastic"} <= {m.name for m in table}
    for m in table:
        assert isinstance(m, MaterialEntry)
        assert m.ns_range == pytest.approx((m.ior - 0.02, m.ior + 0.02), abs=1e-15)


def test_each_material_is_named_at_its_own_index():
    """At its own ior a material is the nearest of all whose ranges hold it, so it is the one named, even
    where ranges overlap (glass 1.5108, rubber 1.515, cardboard 1.52 lie within 0.01)."""
    table = load_materials(tolerance=0.03)
    for m in table:
        assert identify_material(m.ior, table) == m.name


def test_within_tolerance_named_outside_unknown():
    tol = 0.03
    table = load_materials(tolerance=tol)
    ceramic = next(m for m in table if m.name == "ceramic")            # 1.76: no neighbour within 0.06
    assert identify_material(ceramic.ior + 0.9 * tol, table) == "ceramic"
    assert identify_material(ceramic.ior - 0.9 * tol, table) == "ceramic"
    assert identify_material(ceramic.ior + 1.1 * tol, table) == "unknown"
    assert identify_material(ceramic.ior - 1.1 * tol, table) == "unknown"
    # a narrower tolerance un-names the same index
    assert identify_material(ceramic.ior + 0.02, load_materials(tolerance=0.01)) == "unknown"
    for n in (1.0, 1.33, 2.2, 4.0, float("nan"), float("inf"), -float("inf")):
        assert identify_material(n, table) == "unknown"


def test_overlapping_ranges_go_to_the_nearest_ior():
    table = load_materials(tolerance=0.03)
    by = {m.name: m.ior for m in table}
    # 1.513: inside glass (1.5108), rubber (1.515), cardboard (1.52), plastic (1.484) and backdrop (1.49)
    n = 1.513
    hits = [name for name, ior in by.items() if abs(ior - n) <= 0.03]
    assert len(hits) >= 3
    assert identify_material(n, table) == min(hits, key=lambda k: abs(by[k] - n))


def test_explicit_ns_range_replaces_the_tolerance(tmp_path):
    p = tmp_path / "lib.toml"
    p.write_text('[wax]\nior = 1.45\nns_range = [1.40, 1.47]\n'
                 '[gold]\nior = 0.18\n'
                 '[mystery]\nmodel = "dielectric"\n'            # no ior: not identifiable
                 '[named_ior]\nior = "high"\n')                 # non-numeric ior: skipped
    table = load_materials(p, tolerance=0.01)
    assert [m.name for m in table] == ["wax", "gold"]
    wax = table[0]
    assert wax.ns_range == (1.40, 1.47)
    assert identify_material(1.405, table) == "wax"             # 0.045 below its ior, inside its range
    assert identify_material(1.40, table) == "wax" and identify_material(1.47, table) == "wax"   # closed
    assert identify_material(1.475, table) == "unknown"         # 0.025 above: inside ior +- 0.03, not range
    assert identify_material(0.185, table) == "gold"
    assert identify_material(0.20, table) == "unknown"

