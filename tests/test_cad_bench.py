"""The CAD rows of `python -m vecsurf bench` and `python -m vecsurf holes`, at
tiny settings: the bench row's measurements complete, positive and finite
(real measurements, no placeholders; no timings asserted), and the hole hunt
on a CAD part finding no holes. Without the cad extra the bench says the row
is skipped."""

import math

import pytest

from vecsurf import bench

occ = pytest.mark.skipif(not bench.cad_available(), reason="the CAD extra is not installed: pip install .[cad]")


def positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@occ
def test_cad_bench_row_is_measured(variant_llvm, tmp_path):
    row = bench.cad_row(res=16, spp=1, repeats=1, folder=tmp_path)
    assert row["faces"] >= 50 and row["face_types"].get("bspline", 0) > 0, row["face_types"]
    assert sum(row["face_types"].values()) == row["faces"]
    assert row["surfaces"] >= row["faces"]
    assert positive(row["step_read"]) and positive(row["import_s"])
    v = row["vector"]
    assert set(v) == {"load_s", "build_s", "tree_bytes", "domains", "render_s"}
    assert all(positive(x) for x in v.values()), v
    assert v["build_s"] <= v["load_s"]  # the load holds the tree's build
    assert [m["chord"] for m in row["meshes"]] == list(bench.CAD_CHORDS)
    for m in row["meshes"]:
        for key in ("triangles", "vertices", "mesh_s", "mitsuba_s", "render_s", "ratio"):
            assert positive(m[key]), (key, m)
        assert m["bytes"] == bench.mesh_bytes(m["vertices"], m["triangles"], uv=False)
        assert m["ratio"] == pytest.approx(v["render_s"] / m["render_s"])
    # a finer chord error, more triangles
    assert row["meshes"][1]["triangles"] > row["meshes"][0]["triangles"]
    assert (tmp_path / "benchmark_part.vsp").exists()
    table, lines = bench.cad_report(row)
    assert len(table) == len(bench.CAD_CHORDS) and len(lines) == 1 + len(bench.CAD_CHORDS)


def test_cad_bench_row_skips_without_the_extra(monkeypatch, capsys):
    monkeypatch.setattr(bench, "cad_available", lambda: False)
    assert bench.cad_section(16, 1, 1) == ([], [bench.CAD_SKIP])
    assert capsys.readouterr().out.strip() == (
        "CAD row skipped: the cad extra is not installed: pip install .[cad]")


@occ
def test_holes_hunt_part_has_no_holes(variant_llvm):
    from vecsurf.holes import hunt_part

    r = hunt_part("plate_with_holes", rays=3000, seed=1)
    assert r.firm > 2000, r.row()
    assert r.holes == 0 and r.off_surface == 0, (r.row(), r.worst[:2])
    assert r.tree_mb > 0 and r.load_seconds > 0
