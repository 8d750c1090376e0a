"""`python -m vecsurf study --quick`: its tables are complete and say what the
method and the closed forms say they must.

One run (a fresh process, about 20 s on 2 cores) of the quick torus sweep, with
one gamma too fine for the sample budget added, feeds every test. No timing is
asserted, only that times are there and finite.
"""

import csv
import math
import subprocess
import sys
from collections import defaultdict

import pytest

from vecsurf import cli
from vecsurf.study import ALT_COLUMNS, QUICK, REFUSED_COLUMNS, VECTOR_COLUMNS

TEXT_COLUMNS = {"surface", "sweep", "split", "shape", "note"}
TOO_FINE = "2^-16"  # 421^2 x 512^2 samples: far over max_samples


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    gammas = [f"2^{math.log2(g):.0f}" for g in QUICK["gammas"]] + [TOO_FINE]
    r = subprocess.run([sys.executable, "-m", "vecsurf", "study", "--quick", "--no-progress",
                        "-o", str(out), "--gamma", *gammas],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]

    def read(name):
        with open(out / name, newline="") as f:
            return list(csv.DictReader(f))
    return dict(out=out, vector=read("vector.csv"), alt=read("alternatives.csv"),
                refused=read("refused.csv"))


def numeric(rows):
    return [{k: (v if k in TEXT_COLUMNS else float(v)) for k, v in r.items()} for r in rows]


def by_sweep(rows):
    out = defaultdict(list)
    for r in numeric(rows):
        out[r["sweep"]].append(r)
    for rs in out.values():
        rs.sort(key=lambda r: (-r["gamma"], r["min_distance"]))
    return out


def test_every_column_filled_and_finite(study):
    for key, columns in (("vector", VECTOR_COLUMNS), ("alt", ALT_COLUMNS),
                         ("refused", REFUSED_COLUMNS)):
        rows = study[key]
        assert rows, f"{key}: no rows"
        assert list(rows[0]) == columns
        for r in rows:
            for k, v in r.items():
                assert v != "", f"{key}: empty {k}"
                if k not in TEXT_COLUMNS:
                    assert math.isfinite(float(v)), f"{key}: {k} = {v}"
    n = len(QUICK["gammas"])
    assert len(study["vector"]) == 3 * n + len(QUICK["distance_factors"])
    assert len(study["alt"]) == len(QUICK["chord_errors"])
    for r in numeric(study["vector"]) + numeric(study["alt"]):
        assert r["rays"] == QUICK["rays"]
        assert r["load_s"] > 0 and r["bvh_s"] > 0 and r["render_s"] > 0
        assert r["first_render_s"] > 0 and r["render_ratio"] > 0


def test_refused_setting_is_a_row_with_its_reason(study):
    refused = study["refused"]
    assert sorted(r["sweep"] for r in refused) == ["gamma", "neighbors", "split"]
    for r in refused:
        assert float(r["gamma"]) == 2.0**-16
        assert "max_samples" in r["note"] and "samples" in r["note"]


def test_samples_grow_as_one_over_gamma_squared(study):
    """(8): dp is proportional to gamma, the grid's samples to 1/dp^2."""
    for sweep in ("gamma", "neighbors", "split"):
        rows = by_sweep(study["vector"])[sweep]
        for a, b in zip(rows, rows[1:]):  # b has half a's gamma
            assert b["dp"] / a["dp"] == pytest.approx(0.5, rel=1e-3)
            assert 3.5 <= b["samples"] / a["samples"] <= 4.6


def test_leaves_grow_over_the_sweep(study):
    """Finer samples resolve more extrema and normal spread: the finest gamma has
    at least the coarsest's leaves. Not step by step: the root box is padded by
    the margin L_min gamma, so each gamma cuts the octree in other places, and
    extrema are counted as connected sets of samples, which finer samples can
    join (docs/accuracy.md has the Klein bottle's counts)."""
    for sweep, rows in by_sweep(study["vector"]).items():
        if sweep != "min_distance":
            assert rows[-1]["leaves"] >= rows[0]["leaves"], sweep
            assert rows[-1]["surface_leaves"] >= rows[0]["surface_leaves"], sweep


def test_normal_cone_splits_at_least_where_extrema_do(study):
    s = by_sweep(study["vector"])
    for both, paper in zip(s["gamma"], s["split"]):
        assert both["gamma"] == paper["gamma"]
        assert both["surface_leaves"] >= paper["surface_leaves"]


def test_tree_depends_on_min_distance_times_gamma(study):
    """The step (8) and the margin take L_min and gamma only as a product: an
    L_min sweep row equals the gamma sweep row with the same product."""
    s = by_sweep(study["vector"])
    gamma_rows = {round(r["gamma"] * r["min_distance"], 12): r for r in s["gamma"]}
    assert len(s["min_distance"]) == len(QUICK["distance_factors"])
    for r in s["min_distance"]:
        twin = gamma_rows[round(r["gamma"] * r["min_distance"], 12)]
        for k in ("samples", "dp", "leaves", "surface_leaves", "neighbor_leaves", "domains",
                  "tree_memory"):
            assert r[k] == twin[k], k


def test_neighbour_inclusion(study):
    s = by_sweep(study["vector"])
    for on, off in zip(s["gamma"], s["neighbors"]):
        assert on["gamma"] == off["gamma"] and off["neighbors"] == 0 and on["neighbors"] == 1
        assert off["neighbor_leaves"] == 0
        assert on["domains"] == off["domains"] + on["neighbor_leaves"]
        assert on["hole_rate"] <= off["hole_rate"]


def test_vector_hits_against_the_closed_form(study):
    """The bounds of tests/test_intersection.py, at every gamma of the sweep."""
    for r in numeric(study["vector"]):
        if r["split"] != "extrema+normals":
            continue
        assert r["must_hit"] > 0.5 * r["rays"]
        assert r["hole_rate"] == 0 and r["false_hit_rate"] == 0
        assert r["t_err_max"] <= 1e-5 and r["n_err_max"] <= 1e-4
        # the same hits as the reference setting: the same image, bar float rounding
        assert r["image_error"] <= 1e-4


def test_mesh_errors_fall_with_the_chord_error(study):
    """Chord error ~ cell size^2, and so do the t and normal errors: a tenth of the
    chord error gives about ten times the triangles and a tenth of the errors."""
    rows = sorted(numeric(study["alt"]), key=lambda r: -r["chord_error"])
    for a, b in zip(rows, rows[1:]):
        ratio = a["chord_error"] / b["chord_error"]
        assert 0.5 * ratio <= b["triangles"] / a["triangles"] <= 2 * ratio
        for k in ("t_err_mean", "n_err_mean"):
            assert 0.5 * ratio <= a[k] / b[k] <= 2 * ratio, k
        assert b["hole_rate"] <= a["hole_rate"]
        assert b["memory"] == b["vertices"] * 32 + b["triangles"] * 12
    assert rows[-1]["image_error"] < rows[0]["image_error"]
    # the analytic shape is more accurate than the finest mesh
    vec = [r for r in numeric(study["vector"]) if r["sweep"] == "gamma"]
    assert max(r["n_err_mean"] for r in vec) < rows[-1]["n_err_mean"] / 10


def test_markdown_and_plots(study):
    md = (study["out"] / "study.md").read_text()
    assert "### torus" in md and "| alternative |" in md and "Refused by the plugin" in md
    assert md.count("| gamma | 2^") == len(QUICK["gammas"])
    for name in ("study_tradeoff.png", "study_build.png", "study_holes.png"):
        data = (study["out"] / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
        assert f"]({name})" in md


@pytest.mark.parametrize("argv, message", [
    (["--gamma", "2"], "argument --gamma: 2 is outside (0, 1)"),
    (["--gamma", "2^x"], "argument --gamma: '2^x' is not a number"),
    (["--rays", "10"], "argument --rays: 10 is less than 1000"),
    (["--min-distance", "-1"], "argument --min-distance: -1 is outside (0, inf)"),
    (["--chord-error", "0"], "argument --chord-error: 0 is outside (0, 1)"),
    (["--surface", "cube"], "argument --surface: invalid choice: 'cube'"),
])
def test_bad_input_names_the_parameter(capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        cli.main(["study", *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
