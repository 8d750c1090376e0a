"""The plugin's side of CAD parts (docs/cad.md), on part files written here by
hand, so that the truth is a closed form: trimmed faces (a hit counts only
inside the loops, within the stated tolerance), rational Bezier patches (exact
circular arcs), figures that mix expressions and patches, the shared edges of
adjacent faces, the trimmed area and its sampling, face colours, bad files."""

import numpy as np
import pytest

import mitsuba as mi
import drjit as dr

import vecsurf  # noqa: F401  (registers the plugin)

W = np.sqrt(0.5)  # the weight of a quarter circle's middle control point


def face(kind, surfaces, loops, rng=(0, 1, 0, 1), color=-1, tol=1e-7, index=0):
    lines = [f"face {kind} {index} {len(surfaces)}", f"color {color}", f"tolerance {tol!r}",
             "range {} {} {} {}".format(*rng), f"loops {len(loops)}"]
    for loop in loops:
        lines.append(f"loop {len(loop)}")
        lines += [f"{float(u)!r} {float(v)!r}" for u, v in loop]
    for s in surfaces:
        lines += s
    return lines


def expression(x, y, z, rect=(0, 1, 0, 1)):
    return ["expression {} {} {} {}".format(*rect), f"x {x}", f"y {y}", f"z {z}"]


def patch(m, n, points, rect=(0, 1, 0, 1)):
    """points[j][i] = (x, y, z, w): rows along u, one row per v index."""
    lines = ["patch {} {} {} {} {} {}".format(m, n, *rect)]
    for row in points:
        lines += ["{!r} {!r} {!r} {!r}".format(*map(float, p)) for p in row]
    return lines


def part(faces, colors=()):
    lines = ["vecsurf-part 1", f"colors {len(colors)}"]
    lines += ["{} {} {}".format(*c) for c in colors]
    lines.append(f"faces {len(faces)}")
    for f in faces:
        lines += f
    lines.append("end")
    return "\n".join(lines) + "\n"


SQUARE = [(0, 0), (1, 0), (1, 1), (0, 1)]


def circle(cx, cy, r, n, clockwise=False):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False) * (-1 if clockwise else 1)
    return list(zip(cx + r * np.cos(a), cy + r * np.sin(a)))


def inside_polygon(x, y, poly):
    """Even-odd rule, vectorized (the truth for the trims)."""
    inside = np.zeros_like(x, dtype=bool)
    p = np.asarray(poly)
    for a, b in zip(p, np.roll(p, -1, axis=0)):
        crosses = (a[1] > y) != (b[1] > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = a[0] + (y - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
        inside ^= crosses & (x < xs)
    return inside


def distance_to_polygon(x, y, poly):
    p = np.asarray(poly)
    d = np.full_like(x, np.inf)
    for a, b in zip(p, np.roll(p, -1, axis=0)):
        e = b - a
        s = np.clip(((x - a[0]) * e[0] + (y - a[1]) * e[1]) / (e @ e), 0, 1)
        d = np.minimum(d, np.hypot(x - a[0] - s * e[0], y - a[1] - s * e[1]))
    return d


HOLE = circle(0.5, 0.5, 0.25, 256, clockwise=True)


def quarter_cylinder(z0=1.0, z1=2.0):
    """x^2 + y^2 = 1, x, y >= 0, z in [z0, z1]: a rational patch of degrees 2 x 1."""
    arc = [(1, 0, 1), (1, 1, W), (0, 1, 1)]
    return patch(2, 1, [[(x, y, z, w) for x, y, w in arc] for z in (z0, z1)])


def quarter_torus(R=2.0, r=0.5):
    """A quarter of the torus's outer upper quarter: the tensor product of two
    quarter circles (the sweep about z and the profile), exact."""
    sweep = [(1, 0, 1), (1, 1, W), (0, 1, 1)]
    profile = [(R + r, 0, 1), (R + r, r, W), (R, r, 1)]
    rows = []
    for rho, z, wp in profile:      # v along the profile
        rows.append([(rho * cx, rho * cy, z, ws * wp) for cx, cy, ws in sweep])
    return patch(2, 2, rows)


@pytest.fixture(params=["llvm_ad_rgb", "scalar_rgb"])
def variant(request):
    mi.set_variant(request.param)
    return request.param


def load(tmp_path, text, name="part.vsp", **extra):
    path = tmp_path / name
    path.write_text(text)
    shape = {"type": "vectorsurface", "filename": str(path), **extra}
    return mi.load_dict({"type": "scene", "part": shape}), path


def trace(scene, o, d):
    """Hits of the rays o + t d (arrays of 3 rows), in either kind of variant."""
    n = max(np.size(c) for c in list(o) + list(d))
    o = np.array([np.broadcast_to(np.asarray(c, dtype=np.float32), (n,)) for c in o])
    d = np.array([np.broadcast_to(np.asarray(c, dtype=np.float32), (n,)) for c in d])
    if mi.variant().startswith("scalar"):
        out = [[], [], [], [], []]
        for k in range(n):
            si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o[:, k]), mi.Vector3f(*d[:, k])))
            for f, x in zip(out, (si.is_valid(), si.t, list(si.p), list(si.n), si.prim_index)):
                f.append(x)
        hit, t, p, nrm, prim = (np.array(f) for f in out)
        return hit, t, p.T, nrm.T, prim
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o), mi.Vector3f(*d)))
    return (np.array(si.is_valid()), np.array(si.t), np.array(si.p), np.array(si.n),
            np.array(si.prim_index))


def test_plate_with_hole_hits_only_inside_the_trim(variant, tmp_path):
    """A unit square with a round hole: vertical rays hit exactly where the
    even-odd rule of its loops says (away from a band of 1e-6 around the loops)."""
    scene, _ = load(tmp_path, part([face("plane", [expression("u", "v", "0")], [SQUARE, HOLE])]))
    rng = np.random.default_rng(1)
    n = 20000 if variant.startswith("llvm") else 3000
    x, y = rng.uniform(-0.1, 1.1, n), rng.uniform(-0.1, 1.1, n)
    hit, t, p, nrm, _ = trace(scene, (x, y, np.full(n, 0.5)), (0, 0, -1))
    truth = inside_polygon(x, y, SQUARE) & ~inside_polygon(x, y, HOLE)
    clear = np.minimum(distance_to_polygon(x, y, SQUARE), distance_to_polygon(x, y, HOLE)) > 1e-6
    assert clear.sum() > 0.99 * n
    assert np.sum(hit[clear] != truth[clear]) == 0
    assert np.max(np.abs(t[hit] - 0.5)) < 1e-6
    assert np.all(np.abs(nrm[2][hit] - 1) < 1e-6)  # F_u x F_v = +z


def test_rational_patches_are_exact_circles(variant, tmp_path):
    """A quarter cylinder and a quarter torus as rational Bezier patches: every
    ray aimed at them hits on the closed form, with the outward normal."""
    scene, _ = load(tmp_path, part([
        face("cylinder", [quarter_cylinder()], [SQUARE]),
        face("torus", [quarter_torus()], [SQUARE], index=1)]))
    rng = np.random.default_rng(2)
    n = 10000 if variant.startswith("llvm") else 2000
    a, z = rng.uniform(0.01, np.pi / 2 - 0.01, n), rng.uniform(1.001, 1.999, n)
    hit, t, p, nrm, prim = trace(scene, (np.zeros(n), np.zeros(n), z), (np.cos(a), np.sin(a), 0 * a))
    assert hit.all() and np.all(prim == 0)
    assert np.max(np.abs(t - 1)) < 1e-6
    assert np.max(np.abs(nrm[0] - np.cos(a)) + np.abs(nrm[1] - np.sin(a))) < 1e-5
    # The torus from above: points over its quarter annulus R..R+r
    rho, phi = rng.uniform(2.001, 2.49, n), rng.uniform(0.01, np.pi / 2 - 0.01, n)
    x, y = (rho * np.cos(phi)).astype(np.float32), (rho * np.sin(phi)).astype(np.float32)
    hit, t, p, nrm, prim = trace(scene, (x, y, np.full(n, 3.0)), (0, 0, -1))
    assert hit.all() and np.all(prim == 1)
    z_true = np.sqrt(0.25 - (np.hypot(x.astype(float), y.astype(float)) - 2.0) ** 2)
    assert np.max(np.abs((3.0 - t) - z_true)) < 1e-6
    radial = np.hypot(p[0], p[1]) - 2.0
    normal_true = np.stack([radial * p[0] / np.hypot(p[0], p[1]), radial * p[1] / np.hypot(p[0], p[1]), p[2]]) / 0.5
    assert np.max(np.abs(nrm - normal_true)) < 1e-4


def test_shared_edges_have_no_crack(variant, tmp_path):
    """The unit square cut along a wavy line into two faces, one an expression
    and one a (polynomial) patch, whose loops disagree along the cut by up to
    the stated tolerance, as the two sides of a CAD edge do: rays aimed at the
    cut, from above and from below, all hit."""
    tol = 1e-6
    s = np.linspace(0, 1, 101)
    cut = 0.5 + 0.1 * np.sin(2 * np.pi * s)
    jitter = np.random.default_rng(3).uniform(-0.5, 0.5, s.size) * tol
    lower = [(0, 0), (1, 0)] + [(x, y) for x, y in zip(s[::-1], cut[::-1])]
    upper = [(x, y + j) for x, y, j in zip(s, cut, jitter)] + [(1, 1), (0, 1)]
    flat = [[(0, 0, 0, 1), (1, 0, 0, 1)], [(0, 1, 0, 1), (1, 1, 0, 1)]]  # x = u, y = v
    scene, _ = load(tmp_path, part([
        face("plane", [expression("u", "v", "0")], [lower], tol=tol),
        face("bspline", [patch(1, 1, flat)], [upper], tol=tol, index=1)]))
    rng = np.random.default_rng(4)
    n = 10000 if variant.startswith("llvm") else 2000
    x = rng.uniform(0.001, 0.999, n)
    y = np.interp(x, s, cut) + rng.uniform(-1e-7, 1e-7, n)
    for z0, dz in ((1.0, -1.0), (-1.0, 1.0)):
        d = np.stack([rng.normal(0, 0.3, n), rng.normal(0, 0.3, n), np.full(n, dz)])
        o = np.stack([x, y, np.zeros(n)]) - d * abs(z0)
        hit, t, p, _, _ = trace(scene, o, d)
        assert hit.all(), f"{np.sum(~hit)} of {n} rays through the shared edge missed"
        assert np.max(np.abs(p[2])) < 1e-6


def test_trimmed_area_and_its_sampling(tmp_path):
    """surface_area() is the trimmed area (the plate's polygon less its hole,
    plus the quarter cylinder, closed forms), and positions sampled by area
    never fall into the hole and have the density that pdf_position reads."""
    mi.set_variant("llvm_ad_rgb")
    scene, _ = load(tmp_path, part([
        face("plane", [expression("u", "v", "0")], [SQUARE, HOLE]),
        face("cylinder", [quarter_cylinder()], [SQUARE], index=1)]),
        emitter={"type": "area"})
    shape = scene.shapes()[0]
    n_hole = len(HOLE)
    hole_area = 0.5 * n_hole * 0.25 ** 2 * np.sin(2 * np.pi / n_hole)
    plane, cylinder = 1.0 - hole_area, np.pi / 2
    assert abs(shape.surface_area()[0] - (plane + cylinder)) < 1e-4 * (plane + cylinder)
    n = 200000
    ps = shape.sample_position(0.0, mi.Point2f(np.random.default_rng(5).random((2, n))))
    p, pdf = np.array(ps.p), np.array(ps.pdf)
    on_plane = np.abs(p[2]) < 1e-6
    in_hole = on_plane & inside_polygon(p[0], p[1], HOLE) & (distance_to_polygon(p[0], p[1], HOLE) > 1e-5)
    assert in_hole.sum() == 0
    frac, expected = on_plane.mean(), plane / (plane + cylinder)
    assert abs(frac - expected) < 5 * np.sqrt(expected * (1 - expected) / n)
    # Unbiased: the mean of 1 / pdf is the area; on the plane (where |F_u x F_v|
    # is 1) the density is 1 / area in its cut cells too; pdf_position agrees
    area = plane + cylinder
    assert abs(np.mean(1 / pdf) - area) < 5 * np.std(1 / pdf) / np.sqrt(n) + 1e-4 * area
    assert np.max(np.abs(pdf[on_plane] * area - 1)) < 1e-4
    assert np.quantile(np.abs(np.array(shape.pdf_position(ps)) / pdf - 1), 0.99) < 1e-3


def test_face_colors_reach_mesh_attribute(tmp_path):
    """Per-face colours through Mitsuba's mesh_attribute texture ("face_color")."""
    mi.set_variant("llvm_ad_rgb")
    text = part([face("plane", [expression("u", "v", "0")], [SQUARE], color=0),
                 face("plane", [expression("u", "v", "1")], [SQUARE], color=1, index=1),
                 face("plane", [expression("u", "v", "2")], [SQUARE], index=2)],
                colors=[(1, 0, 0), (0, 0.5, 0)])
    scene, _ = load(tmp_path, text)
    tex = mi.load_dict({"type": "mesh_attribute", "name": "face_color"})
    n = 64
    o = (np.full(n, 0.5), np.full(n, 0.5), np.linspace(-0.5, 2.5, n))
    for z, rgb in ((0.5, (1, 0, 0)), (1.5, (0, 0.5, 0)), (2.5, (0.8, 0.8, 0.8))):
        ray = mi.Ray3f(mi.Point3f(0.5, 0.5, z), mi.Vector3f(0, 0, -1))
        si = scene.ray_intersect(ray)
        assert np.allclose(np.array(tex.eval(si)).ravel(), rgb, atol=1e-6)


@pytest.mark.parametrize("text, message", [
    ("vecsurf-part 1\ncolors 0\nfaces 1\nface plane 0 1\ncolor 0\n", "colour index out of range"),
    ("vecsurf-part 1\ncolors 0\nfaces 1\nface plane 0 1\ncolor -1\ntolerance 1e-7\nrange 0 1 0 1\n"
     "loops 1\nloop 4\n0 0\n1 0\n1 1\n0 1\npatch 1 1 0 1 0 1\n0 0 0 1\n1 0 0 -1\n", "weight > 0"),
    ("vecsurf-part 1\ncolors 0\nfaces 1\nface plane 0 1\ncolor -1\ntolerance 1e-7\nrange 0 1 0 1\n"
     "loops 1\nloop 4\n0 0\n1 0\n1 1\n", "the file ends early"),
    ("vecsurf-part 1\ncolors 0\nfaces 1\nface plane 0 1\ncolor -1\ntolerance 1e-7\nrange 0 1 0 1\n"
     "loops 1\nloop 4\n0 0\n1 0\n1 1\n0 1\nexpression 0 1 0 1\nx u\ny v\nz sin(\nend\n", "line 17"),
])
def test_bad_part_files_name_the_line(tmp_path, text, message):
    mi.set_variant("scalar_rgb")
    with pytest.raises(RuntimeError, match="parameter 'filename'") as e:
        load(tmp_path, text)
    assert message in str(e.value)


def test_gallery_part_renders_with_the_stock_mitsuba_command(tmp_path):
    """scenes/bottle.xml, a CAD part from its shipped part file, through the
    `mitsuba` executable (no Open CASCADE needed to render it)."""
    import subprocess
    from conftest import ROOT

    out = tmp_path / "bottle.exr"
    exe = ROOT / ".venv" / "bin" / "mitsuba"
    r = subprocess.run([str(exe) if exe.exists() else "mitsuba", "-m", "llvm_ad_rgb", "-a",
                        vecsurf.plugin_dir(), "-Dspp=4", "-Dresx=64", "-Dresy=48", "-o", str(out),
                        str(ROOT / "scenes" / "bottle.xml")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    mi.set_variant("llvm_ad_rgb")
    img = np.array(mi.Bitmap(str(out)))
    assert img.shape[:2] == (48, 64) and np.isfinite(img).all()
    # The bottle (blue) against the grey stage: its middle column is bluer than red
    mid = img[10:40, 28:36]
    assert np.mean(mid[..., 2] > 1.3 * mid[..., 0]) > 0.8


def test_part_with_to_world(tmp_path):
    """to_world scales the part and its trims' tolerance: twice the size, four
    times the area, the hole still where the loops say."""
    mi.set_variant("llvm_ad_rgb")
    scene, _ = load(tmp_path, part([face("plane", [expression("u", "v", "0")], [SQUARE, HOLE])]),
                    to_world=mi.ScalarTransform4f().translate([1, 2, 3]) @ mi.ScalarTransform4f().scale(2.0))
    n_hole = len(HOLE)
    area = 1.0 - 0.5 * n_hole * 0.25 ** 2 * np.sin(2 * np.pi / n_hole)
    assert abs(scene.shapes()[0].surface_area()[0] - 4 * area) < 1e-4 * 4 * area
    rng = np.random.default_rng(9)
    x, y = rng.uniform(0, 1, 5000), rng.uniform(0, 1, 5000)
    hit, t, p, _, _ = trace(scene, (1 + 2 * x, 2 + 2 * y, np.full(5000, 4.0)), (0, 0, -1))
    truth = ~inside_polygon(x, y, HOLE)
    clear = distance_to_polygon(x, y, HOLE) > 1e-6
    assert np.sum(hit[clear] != truth[clear]) == 0
    assert np.max(np.abs(p[2][hit] - 3)) < 1e-5


def test_nearest_root_that_the_trim_keeps(variant, tmp_path):
    """A half cylinder (y >= 0) trimmed to its left quarter: a ray along -x at
    height y = 0.5 crosses it twice, first where the trim cuts it away; the hit
    is the second crossing, on the kept quarter (the piece's nearest root that
    counts, not its nearest root)."""
    arc = "cos(u)", "sin(u)", "v"
    keep = [(np.pi / 2, 0), (np.pi, 0), (np.pi, 1), (np.pi / 2, 1)]
    scene, _ = load(tmp_path, part([face("cylinder", [expression(*arc, rect=(0, np.pi, 0, 1))], [keep],
                                         rng=(0, np.pi, 0, 1))]))
    rng = np.random.default_rng(10)
    n = 2000 if variant.startswith("llvm") else 300
    y, z = rng.uniform(0.05, 0.95, n), rng.uniform(0.05, 0.95, n)
    hit, t, p, nrm, _ = trace(scene, (np.full(n, 2.0), y, z), (-1, 0, 0))
    assert hit.all()
    assert np.max(np.abs(p[0] + np.sqrt(1 - y ** 2))) < 1e-5
    # From the other side the kept quarter is the first crossing
    hit, t, p, nrm, _ = trace(scene, (np.full(n, -2.0), y, z), (1, 0, 0))
    assert hit.all() and np.max(np.abs(p[0] + np.sqrt(1 - y ** 2))) < 1e-5
    # Rays that cross only the quarter cut away miss
    x = rng.uniform(0.1, 0.9, n)
    hit, _, _, _, _ = trace(scene, (x, np.full(n, 2.0), z), (0, -1, 0))
    assert not hit.any()
