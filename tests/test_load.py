"""The plugin loads from XML, from a dict and through the stock `mitsuba` command."""

import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import mitsuba as mi
import vecsurf

from conftest import ROOT, TORUS, run_python

XML = """<scene version="3.0.0">
    <shape type="vectorsurface">
        <string name="x" value="(R + r*cos(v)) * cos(u)"/>
        <string name="y" value="(R + r*cos(v)) * sin(u)"/>
        <string name="z" value="r*sin(v)"/>
        <float name="u_min" value="0"/> <string name="u_max" value="2*pi"/>
        <float name="v_min" value="0"/> <string name="v_max" value="2*pi"/>
        <float name="R" value="1"/> <float name="r" value="0.35"/>
        <transform name="to_world"> <rotate x="1" angle="30"/> </transform>
        <bsdf type="roughconductor"/>
    </shape>
</scene>"""

VARIANTS = ["scalar_rgb", "scalar_spectral", "llvm_ad_rgb", "llvm_ad_spectral", "llvm_ad_mono"]


@pytest.mark.parametrize("variant", VARIANTS)
def test_load_xml_and_dict(variant):
    mi.set_variant(variant)
    scene = mi.load_string(XML)
    (shape,) = scene.shapes()
    assert shape.class_name() == "VectorSurface"
    # One Embree primitive: the shape walks its own tree of domains
    assert shape.primitive_count() == 1
    assert int(re.search(r"domains = (\d+)", str(shape)).group(1)) > 8
    # The torus' area is 4 pi^2 R r; the rotation does not change it
    assert abs(float(dr_scalar(shape.surface_area())) - 4 * np.pi**2 * 0.35) < 1e-6 * 13.8
    d = mi.load_dict(dict(TORUS))
    assert d.primitive_count() == 1
    bb = d.bbox()
    assert np.allclose(np.array(bb.min), [-1.35, -1.35, -0.35], atol=1e-2)
    assert np.allclose(np.array(bb.max), [1.35, 1.35, 0.35], atol=1e-2)


def dr_scalar(x):
    a = np.array(x).ravel()
    return a[0] if a.size else x


def test_plugin_dir_command():
    out = subprocess.run([sys.executable, "-m", "vecsurf", "plugin-dir"], capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == vecsurf.plugin_dir()
    assert (vecsurf.PLUGIN_DIR / "plugins" / "vectorsurface.so").exists()


def test_resolver_registered_for_variant_set_after_import():
    r = run_python(textwrap.dedent("""
        import vecsurf, mitsuba as mi
        mi.set_variant('scalar_spectral')
        s = mi.load_dict({'type': 'vectorsurface', 'x': 'u', 'y': 'v', 'z': 'u*v'})
        print(s.primitive_count())
    """))
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.strip()) >= 1


def test_stock_mitsuba_command(tmp_path):
    scene = tmp_path / "torus.xml"
    scene.write_text(XML.replace("<scene version=\"3.0.0\">", """<scene version="3.0.0">
    <sensor type="perspective">
        <transform name="to_world"><lookat origin="0,-5,2" target="0,0,0" up="0,0,1"/></transform>
        <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="32"/></film>
        <sampler type="independent"><integer name="sample_count" value="4"/></sampler>
    </sensor>
    <integrator type="depth"/>
    <emitter type="constant"/>"""))
    out = tmp_path / "out.exr"
    mitsuba_exe = ROOT / ".venv" / "bin" / "mitsuba"
    exe = str(mitsuba_exe) if mitsuba_exe.exists() else "mitsuba"
    r = subprocess.run([exe, "-m", "scalar_rgb", "-a", vecsurf.plugin_dir(), "-o", str(out),
                        str(scene)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    img = np.array(mi.Bitmap(str(out)))
    assert img.shape[:2] == (32, 32)
    assert np.isfinite(img).all()
    # Depth: 0 on the background, about 4 to 6 on the torus, which covers a good
    # part of the frame
    covered = np.count_nonzero((img[..., 0] > 3.5) & (img[..., 0] < 6.5))
    assert covered > 0.15 * 32 * 32
    assert img[0, 0, 0] == 0


def test_cuda_variant_clear_error():
    r = run_python(textwrap.dedent("""
        import vecsurf, mitsuba as mi
        try:
            mi.set_variant('cuda_ad_rgb')
        except Exception as e:
            print('NO_CUDA_VARIANT', e)
            raise SystemExit(0)
        try:
            mi.load_dict({'type': 'vectorsurface', 'x': 'u', 'y': 'v', 'z': '0'})
        except Exception as e:
            print('ERROR', e)
    """))
    assert r.returncode == 0, r.stderr
    if "NO_CUDA_VARIANT" in r.stdout:
        # Without a GPU driver the variant cannot even be set; the CLI still refuses it
        r2 = subprocess.run([sys.executable, "-m", "vecsurf", "render", "--variant",
                             "cuda_ad_rgb"], capture_output=True, text=True)
        assert r2.returncode != 0
        assert "OptiX" in r2.stderr and "llvm_ad_rgb" in r2.stderr
    else:
        assert "ERROR" in r.stdout
        assert "OptiX" in r.stdout and "llvm_ad_rgb" in r.stdout
