"""Shared fixtures and closed-form references for the vecsurf tests."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import mitsuba as mi
import vecsurf  # noqa: F401  (registers the plugin folder)
# the closed forms and ray helpers live in the package, shared with `vecsurf study`
from vecsurf.truth import (SPHERE, TORUS, angle_between, mi_rays, random_rays,  # noqa: F401
                           sphere_hits, torus_distance, torus_hits, torus_normal, trace)

ROOT = Path(__file__).resolve().parent.parent
FAILURES = ROOT / "tests" / "_failures"

# The same torus as a scene file holding only it
TORUS_XML = """<scene version="3.0.0">
    <shape type="vectorsurface">
        <string name="x" value="(R + r*cos(v)) * cos(u)"/>
        <string name="y" value="(R + r*cos(v)) * sin(u)"/>
        <string name="z" value="r*sin(v)"/>
        <string name="u_max" value="2*pi"/> <string name="v_max" value="2*pi"/>
        <float name="R" value="1"/> <float name="r" value="0.35"/>
    </shape>
</scene>"""


def kernel_size() -> int:
    """Operations in the largest kernel of an 8 x 8 `path` render of a built-in
    sphere under a constant sky (llvm_ad_rgb).

    Dr.Jit traces every live instance of a class into each of the class's
    virtual calls, in every kernel of the process, whichever scene the
    instance belongs to: a vector emitter that stays alive makes this probe's
    kernel 7 400 operations larger (1 143 without it). A gradient render has
    many emitter calls, and LLVM then compiles its kernels for minutes
    (docs/robustness.md)."""
    import drjit as dr
    previous = mi.variant()
    mi.set_variant("llvm_ad_rgb")
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "path"}, "sky": {"type": "constant"},
        "ball": {"type": "sphere"},
        "sensor": {"type": "perspective",
                   "to_world": mi.ScalarTransform4f().look_at([0, -4, 0], [0, 0, 0], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 8, "height": 8},
                   "sampler": {"type": "independent", "sample_count": 1}}})
    history = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        mi.render(scene, seed=0)
        dr.eval()
        kernels = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, history)
        del scene
        if previous:
            mi.set_variant(previous)
    return max(k.get("operation_count", 0) for k in kernels)


_KERNEL_SIZE = []  # the probe's size before the next file (before the first: the baseline)


@pytest.fixture(scope="module", autouse=True)
def nothing_outlives_its_module(request):
    """A test file leaves no Mitsuba object alive (a module-level cache of
    scenes, a reference cycle): it would be traced into every kernel of the
    files that run after it in the same process."""
    if not _KERNEL_SIZE:
        gc.collect()
        _KERNEL_SIZE.append(kernel_size())
    failed = request.session.testsfailed
    yield
    gc.collect()
    before, after = _KERNEL_SIZE[0], kernel_size()
    _KERNEL_SIZE[0] = after  # each file answers for its own growth only
    # (a failed test's traceback holds its objects; the failure says enough)
    if after > before and request.session.testsfailed == failed:
        pytest.fail(f"{request.module.__name__} left Mitsuba objects alive: a probe render's kernel "
                    f"grew from {before} to {after} operations (Dr.Jit traces every live "
                    "shape and emitter into every kernel); release scenes at the end of the "
                    "test or in a fixture's teardown", pytrace=False)


@pytest.fixture
def variant_llvm():
    mi.set_variant("llvm_ad_rgb")
    yield "llvm_ad_rgb"


@pytest.fixture
def variant_scalar():
    mi.set_variant("scalar_rgb")
    yield "scalar_rgb"


def run_python(code: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run code in a fresh interpreter: a crash fails a test instead of the run."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ))


def load_in_subprocess(load: str, variant: str = "scalar_rgb") -> str:
    """Run `load` (Python that loads something) in a fresh interpreter; its
    stdout ends with ALIVE if the process survived, and holds LOADED or
    ERROR: <message>. A crash fails the calling test, not the run."""
    r = run_python(textwrap.dedent(f"""
        import mitsuba as mi, vecsurf
        mi.set_variant({variant!r})
        try:
            {load}
            print('LOADED')
        except Exception as e:
            print('ERROR:', e)
        print('ALIVE')
    """))
    assert r.returncode == 0, r.stderr
    return r.stdout


def save_failure_images(name: str, images: dict) -> Path:
    """Write images (EXR and PNG) for a failed comparison; returns the folder."""
    folder = FAILURES / name
    folder.mkdir(parents=True, exist_ok=True)
    for key, img in images.items():
        bmp = mi.Bitmap(np.ascontiguousarray(np.asarray(img, dtype=np.float32)))
        bmp.write(str(folder / f"{key}.exr"))
        bmp.convert(mi.Bitmap.PixelFormat.RGB if bmp.channel_count() >= 3 else mi.Bitmap.PixelFormat.Y,
                    mi.Struct.Type.UInt8, srgb_gamma=True).write(str(folder / f"{key}.png"))
    return folder
