"""Issue 20 part 1: the shadow of a small, distant vector occluder under a small
light, differentiated by Mitsuba's projective integrators with their default
octree guiding of indirect visibility, against central differences and the
built-in sphere. The configuration is the AD-integrator suite's "translate
occluder, area light" (tools/shadow_gradient.py builds it).

The guiding estimates each octree leaf's mass from a few uniform samples of the
boundary sample space and drops the leaves that saw none. The vector sphere's
points of [0, 1]^2 were once cells in slivers 1/4096 wide (area_sampling.h):
the octree could not resolve them and two thirds of the gradient went missing
(measured -0.00077 against -0.00239 by central differences at 24 px). The
projection of guiding rays onto the contour (silhouette.h) also steps along the
gradient on the surface now, as Mitsuba's sphere projects.

CI runs it scaled down; `VECSURF_FULL=1` runs the suite's 128 x 128 pixels at
128 spp backward (docs/differentiable.md quotes both).
"""

import os
import sys
from pathlib import Path

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
import shadow_gradient as sg  # noqa: E402

FULL = os.environ.get("VECSURF_FULL") == "1"
# pixels, spp, proj_seed_spp (the integrator's default is 512, the suite's
# 4192), the octree's first cut along the direction (the integrator's 100:
# its leaves' uniform samples are most of the cost on this shape)
RES, SPP, SEED_SPP, X_SLICES = (128, 128, 4192, 0) if FULL else (16, 128, 256, 10)


@pytest.fixture(scope="module")
def central():
    """Central differences of `path` renders (the primal images of the two
    occluders are the same: the built-in one renders faster)."""
    mi.set_variant("llvm_ad_rgb")
    spp = 2048 if FULL else 1024
    return np.mean([sg.central("builtin", RES, spp, 0.01, 100 + s).mean() for s in range(2)])


@pytest.mark.parametrize("integrator", ["direct_projective"] + (["prb_projective"] if FULL else []))
def test_occluder_shadow_gradient_matches_central_differences(integrator, central):
    """Backward d(mean)/dx with octree guiding: the vector occluder's error
    against central differences at most the built-in sphere's plus 0.2 (both
    lose a little mass at these settings), and under 0.3. Measured at 16 px,
    proj_seed_spp 512: built-in -0.00249, vector -0.00273, before the fix
    +0.00035, central differences -0.0026."""
    mi.set_variant("llvm_ad_rgb")
    sg.X_SLICES = X_SLICES
    out = {k: sg.backward(k, RES, SPP, integrator, "octree", 0, SEED_SPP)
           for k in ("builtin", "vector")}
    assert central < -0.001
    err = {k: abs(v / central - 1) for k, v in out.items()}
    assert err["vector"] < 0.3, f"vector {out['vector']:.5f}, central {central:.5f}"
    assert err["vector"] < err["builtin"] + 0.2, (out, central)


@pytest.mark.parametrize("integrator", ["direct_projective"] + (["prb_projective"] if FULL else []))
def test_occluder_shadow_gradient_forward_matches_central_differences(integrator, central):
    """The same derivative in forward mode (`mi.render`, then `dr.forward`):
    the vector occluder's error against central differences at most the
    built-in sphere's plus 0.2, and under 0.3. Measured at 16 px (seed 0):
    built-in -0.00258, vector -0.00259, central differences -0.0026; at the
    suite's 128 px (VECSURF_FULL=1, 1 024 spp) docs/differentiable.md has
    both."""
    mi.set_variant("llvm_ad_rgb")
    sg.X_SLICES = X_SLICES
    spp = 1024 if FULL else 128
    out = {k: float(sg.forward(k, RES, spp, integrator, "octree", 0, SEED_SPP).mean())
           for k in ("builtin", "vector")}
    err = {k: abs(v / central - 1) for k, v in out.items()}
    assert err["vector"] < 0.3, f"vector {out['vector']:.5f}, central {central:.5f}"
    assert err["vector"] < err["builtin"] + 0.2, (out, central)
