"""The hole hunt (issue 17): random rays against catalog surfaces and random
smooth surfaces, each against a fine mesh of the same formulas made by numpy
(`vecsurf.truth.Parametric`, no code shared with the plugin) and polished by
Newton on F in float64.

Required on every surface: no hole (a firm truth hit, |cos| >= 0.05, that
the shape misses or hits farther than 1e-4 of the diagonal) and no hit off
the surface. CI runs every catalog surface with fewer rays than the full hunt
(`python -m vecsurf holes`: 30 000 rays each against 1000 x 1000 meshes).

The same with rays spawned from the shape's own hits (`spawned`: bounces and
shadow rays as Mitsuba spawns them, to either side, a third within 15 degrees
of the tangent plane), which the convex caps' proof (convex_caps.h) settles a
whole cap at a time: no crossing beyond 1e-3 of the diagonal missed or passed,
no acne (a hit nearer than 1e-6 of it).
"""

import numpy as np
import pytest

import mitsuba as mi

from vecsurf.holes import CATALOG, PATCH_CATALOG, degenerate, hunt, hunt_patches, random_smooth_surface


@pytest.mark.parametrize("name", sorted(CATALOG))
def test_catalog_surface_has_no_holes(variant_llvm, name):
    r = hunt(name, CATALOG[name], rays=6000, mesh_res=700, seed=1)
    assert r.firm > 500, f"{name}: too few firm rays ({r.firm}) to judge"
    assert r.holes == 0, f"{name}: {r.holes} holes of {r.firm} firm rays, e.g. {r.worst[:2]}"
    assert r.off_surface == 0, f"{name}: {r.off_surface} hits off the surface"


@pytest.mark.parametrize("name", sorted(CATALOG))
def test_catalog_surface_spawned_rays_have_no_holes(variant_llvm, name):
    r = hunt(name, CATALOG[name], rays=6000, mesh_res=700, seed=3, spawned=True)
    assert r.firm > 200, f"{name}: too few firm rays ({r.firm}) to judge"
    assert r.holes == 0, f"{name}: {r.row()}, e.g. {r.worst[:2]}"
    assert r.off_surface == 0, f"{name}: {r.off_surface} hits off the surface"


@pytest.mark.parametrize("spawned", [False, True], ids=["from-afar", "spawned"])
def test_teapot_patches_have_no_holes(variant_llvm, spawned):
    """Newell's teapot: collapsed rows (the lid's and the bottom's centres),
    the spout and handle meeting the body; truth from numpy's Bernstein basis."""
    r = hunt_patches("teapot", PATCH_CATALOG["teapot"](), rays=6000, mesh_res=120, seed=1, spawned=spawned)
    assert r.firm > (2000 if not spawned else 500), r.row()
    assert r.holes == 0 and r.off_surface == 0, (r.row(), r.worst[:2])


def test_catalog_trees_stay_small(variant_llvm):
    """At the defaults no catalog surface builds a tree over 4 MB."""
    from vecsurf.bench import tree_stats

    for name, shape in CATALOG.items():
        scene = mi.load_dict({"type": "scene", "s": dict(shape, type="vectorsurface")})
        mb = tree_stats(scene.shapes()[0])["tree_memory"] / 2**20
        assert mb <= 4.0, f"{name}: tree of {mb:.2f} MB"


@pytest.mark.parametrize("spawned", [False, True], ids=["from-afar", "spawned"])
def test_random_smooth_surfaces_have_no_holes(variant_llvm, spawned):
    """Random smooth surfaces (sums of sines, exponentials and monomials in
    u, v): 0 holes on each; the full run (`python -m vecsurf holes --random
    300`) holds 300 of them."""
    rng = np.random.default_rng(2026 + spawned)
    done = 0
    while done < 12:
        shape = random_smooth_surface(rng)
        if degenerate(shape):
            continue
        r = hunt(f"random {done}", shape, rays=2000, mesh_res=500, seed=done, spawned=spawned)
        assert r.holes == 0 and r.off_surface == 0, (shape, r.row(), r.worst[:2])
        done += 1


@pytest.mark.parametrize("o, d, t", [
    ((-1.947560655106924, 2.415883266861737, -6.133466560157182),
     (0.2502639013885668, -0.40083749849031414, 0.8813043058250658), 5.824947),
    ((-0.94522702736378, 3.4523333309287643, 5.868296232563712),
     (0.07747090985302683, -0.5551946875324784, -0.8281045326903228), 5.880831),
    ((-1.5311817352973613, -2.990090679990537, 5.996956880497406),
     (0.1748089794824157, 0.5145526075468251, -0.8394506744050417), 5.952799),
])
def test_bohemian_dome_nearest_root(variant_llvm, o, d, t):
    """The issue's rays near the dome's singular points get the nearest root
    (t from Newton on F in float64), not a farther sheet."""
    from vecsurf.truth import trace

    scene = mi.load_dict({"type": "scene", "s": dict(CATALOG["bohemian_dome"], type="vectorsurface")})
    valid, tt, _, _, _ = trace(scene, np.array([o]), np.array([d]))
    assert valid[0] and abs(tt[0] - t) <= 1e-4 * 4.6


def test_folded_random_surface_issue_rays(variant_llvm):
    """The issue's random surface folds onto itself (F(u, v) = F(u, pi - v)):
    its normals cancel, and a domain was left unsplit; a miss and a farther root."""
    from vecsurf.truth import trace

    scene = mi.load_dict({"type": "scene", "s": dict(CATALOG["random_issue17"], type="vectorsurface")})
    o = np.array([[-0.005554423642329334, -2.4836748891200937, 3.5536824975992567],
                  [-1.480881781248665, -3.5158034618810454, -2.285911152676972]])
    d = np.array([[-0.15935852536640002, 0.6314997447505284, -0.7588233870757174],
                  [0.5081070578003057, 0.7434397702033629, 0.43488449718688266]])
    valid, t, _, _, _ = trace(scene, o, d)
    assert valid.all()
    assert np.abs(t - [4.727669, 4.167122]).max() <= 1e-4 * 3
