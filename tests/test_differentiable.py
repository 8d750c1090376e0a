"""Differentiable and editable: the named constants and to_world in mi.traverse,
derivatives of the hit by implicit differentiation against central differences of
closed forms, forward against reverse mode, edits that rebuild the tree (and
those that must not), and values that make the surface undefined."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import (SPHERE, TORUS, mi_rays, random_rays, run_python, torus_hits,
                      torus_normal)

R0, r0 = TORUS["R"], TORUS["r"]


def builds(shape):
    line = next(l for l in str(shape).splitlines() if "builds = " in l)
    return int(line.split("=")[1].strip(" ,"))


def oblique_torus_rays(n, seed):
    """n rays that hit the torus at |cos(ray, normal)| >= 0.3 (float32, as traced)."""
    rng = np.random.default_rng(seed)
    o, d = random_rays(20 * n, [-1.35, -1.35, -0.35], [1.35, 1.35, 0.35], rng)
    hit, t, nrm = torus_hits(o, d)
    keep = np.flatnonzero(hit & (np.abs(np.sum(nrm * d, axis=1)) >= 0.3))[:n]
    assert len(keep) == n
    return o[keep], d[keep]


def torus_truth(o, d, R, r):
    """t, p and n of the closed-form torus (float64 on the float32 rays)."""
    hit, t, _ = torus_hits(o, d, R=R, r=r)
    assert hit.all()
    p = o.astype(np.float64) + t[:, None] * d.astype(np.float64)
    return t, p, torus_normal(p, R)


def vec(x, k):
    return np.stack([np.array(x[i], dtype=np.float64) for i in range(k)], axis=1)


def test_traverse_lists_constants_and_to_world(variant_llvm):
    params = mi.traverse(mi.load_dict({"type": "scene", "torus": dict(TORUS)}))
    for key in ("torus.R", "torus.r", "torus.to_world"):
        assert not params.flags(key) & mi.ParamFlags.NonDifferentiable
        assert params.flags(key) & mi.ParamFlags.Discontinuous
    assert params["torus.R"][0] == R0 and params["torus.r"][0] == pytest.approx(r0)


def test_torus_derivatives_against_closed_form(variant_llvm):
    """dt, dp, dn with respect to R and r on 100 oblique rays, forward mode, against
    central differences (h = 1e-5) of the quartic's root: within 1e-4 (measured in
    float32: at most 1.4e-6 for t and p, 3.3e-6 for n)."""
    o, d = oblique_torus_rays(100, seed=11)
    scene = mi.load_dict({"type": "scene", "torus": dict(TORUS)})
    params = mi.traverse(scene)
    h = 1e-5
    for key, at in (("torus.R", lambda x: (R0 + x, r0)), ("torus.r", lambda x: (R0, r0 + x))):
        dr.enable_grad(params[key])
        params.update()
        si = scene.ray_intersect(mi_rays(o, d))
        dr.forward(params[key])
        dt, dp, dn = (np.array(dr.grad(si.t), np.float64), vec(dr.grad(si.p), 3),
                      vec(dr.grad(si.n), 3))
        dr.disable_grad(params[key])
        params.update()
        plus, minus = torus_truth(o, d, *at(h)), torus_truth(o, d, *at(-h))
        cd = [(a - b) / (2 * h) for a, b in zip(plus, minus)]
        assert np.max(np.abs(dt - cd[0])) <= 1e-4, key
        assert np.max(np.abs(dp - cd[1])) <= 1e-4, key
        assert np.max(np.abs(dn - cd[2])) <= 1e-4, key


def test_forward_and_reverse_agree(variant_llvm):
    """A loss of t, p and n on 100 rays; its gradient with respect to R, r, a translation
    and the rays' origin, by reverse mode once and forward mode per parameter: the same
    to 1e-5 relative (measured: 5.7e-6, float32 sums in two orders)."""
    o, d = oblique_torus_rays(100, seed=12)
    scene = mi.load_dict({"type": "scene", "torus": dict(TORUS)})
    params = mi.traverse(scene)
    rng = np.random.default_rng(0)
    w_t, w_p, w_n = rng.normal(size=100), rng.normal(size=(100, 3)), rng.normal(size=(100, 3))

    def evaluate():
        """Fresh inputs R, r, shift, origin (attached) and the loss."""
        x = [mi.Float(R0), mi.Float(r0), mi.Vector3f(0.0), mi.Vector3f(0.0)]
        dr.enable_grad(x)
        params["torus.R"], params["torus.r"] = x[0], x[1]
        params["torus.to_world"] = mi.Transform4f().translate(x[2])
        params.update()
        ray = mi_rays(o, d)
        ray.o += x[3]
        si = scene.ray_intersect(ray)
        loss = dr.sum(si.t * mi.Float(w_t))
        for i in range(3):
            loss += dr.sum(si.p[i] * mi.Float(w_p[:, i])) + dr.sum(si.n[i] * mi.Float(w_n[:, i]))
        return x, loss

    (R, r, shift, origin), loss = evaluate()
    dr.backward(loss)
    reverse = np.r_[dr.grad(R)[0], dr.grad(r)[0], np.array(dr.grad(shift)).ravel(),
                    np.array(dr.grad(origin)).ravel()]

    # Forward mode seeds every input (the others with 0): from one input alone,
    # Dr.Jit 1.5 refuses to cross the edges of the others into a symbolic call
    forward = []
    for seed in np.eye(8):
        x, loss = evaluate()
        for v, g in zip(x, [seed[0], seed[1], mi.Vector3f(seed[2:5]), mi.Vector3f(seed[5:])]):
            dr.set_grad(v, g)
        dr.enqueue(dr.ADMode.Forward, *x)
        dr.traverse(dr.ADMode.Forward)
        forward.append(dr.grad(loss)[0])
    forward = np.array(forward)
    assert np.all(np.abs(reverse) > 1e-3)
    assert np.max(np.abs(forward - reverse) / np.abs(reverse)) <= 1e-5


def test_edit_constant_rebuilds_bsdf_does_not(variant_llvm):
    """R = 1.2 through mi.traverse: rays hit the new torus (t within 1e-5 relative of the
    quartic's); a new BSDF reflectance, or gradients on a constant whose value stays, do
    not rebuild the tree."""
    scene = mi.load_dict({"type": "scene", "torus": dict(TORUS)})
    shape = scene.shapes()[0]
    params = mi.traverse(scene)
    assert builds(shape) == 1

    params["torus.R"] = 1.2
    params.update()
    assert builds(shape) == 2
    rng = np.random.default_rng(13)
    o, d = random_rays(5000, [-1.55, -1.55, -0.35], [1.55, 1.55, 0.35], rng)
    hit, tt, tn = torus_hits(o, d, R=1.2)
    must = hit & (np.abs(np.sum(tn * d, axis=1)) >= 1e-2)
    si = scene.ray_intersect(mi_rays(o, d))
    valid, t = np.array(si.is_valid()), np.array(si.t, np.float64)
    assert np.count_nonzero(must) > 1000 and valid[must].all()
    assert np.max(np.abs(t[must] - tt[must]) / tt[must]) <= 1e-5

    params["torus.bsdf.reflectance.value"] = 0.25
    params.update()
    dr.enable_grad(params["torus.r"])
    params.update()
    assert builds(shape) == 2


def test_edit_in_scalar_variant(variant_scalar):
    """The same edit in scalar_rgb: t of the ray along -y through (0, 0, 0.1)
    is y_out - sqrt(...): 3 - (R + sqrt(r^2 - 0.01)) with R = 1.2, r = 0.3."""
    scene = mi.load_dict({"type": "scene", "torus": dict(TORUS)})
    params = mi.traverse(scene)
    params["torus.R"] = 1.2
    params["torus.r"] = 0.3
    params.update()
    si = scene.ray_intersect(mi.Ray3f([0, 3, 0.1], [0, -1, 0]))
    assert si.t == pytest.approx(3 - (1.2 + np.sqrt(0.09 - 0.01)), rel=1e-6)


def test_undefined_value_is_refused():
    """k = -5 makes sqrt(k - u^2) undefined everywhere: update() raises the error that
    loading gives, names the value, keeps the previous surface, and Python lives on."""
    r = run_python(textwrap.dedent("""
        import mitsuba as mi, vecsurf
        mi.set_variant("llvm_ad_rgb")
        S = {"type": "vectorsurface", "x": "u", "y": "v", "z": "sqrt(k - u*u)",
             "u_min": -1.0, "u_max": 1.0, "v_min": -1.0, "v_max": 1.0, "k": 2.0}
        scene = mi.load_dict({"type": "scene", "s": S})
        params = mi.traverse(scene)
        params["s.k"] = -5.0
        try:
            params.update()
            print("NO ERROR")
        except RuntimeError as e:
            print("ERROR:", e)
        print("K", params["s.k"][0])
        print("T", scene.ray_intersect(mi.Ray3f([0.1, 0.2, 5], [0, 0, -1])).t[0])
        print("ALIVE")
    """))
    assert r.returncode == 0, r.stderr
    out = dict(line.split(" ", 1) for line in r.stdout.strip().splitlines() if " " in line)
    assert "not finite" in out["ERROR:"] and "sqrt" in out["ERROR:"] and "k = -5" in out["ERROR:"]
    assert float(out["K"]) == 2.0
    assert float(out["T"]) == pytest.approx(5 - np.sqrt(2 - 0.01), rel=1e-6)
    assert "ALIVE" in r.stdout


def test_gradients_at_poles_are_finite(variant_llvm):
    """Rays through both poles of a vector sphere (from outside, and from the centre):
    dt/da is -1, -1 and +1 (t = 3 - a, 3 - a, a), and the reverse-mode gradient of every
    field of the interaction (v is undefined at a pole, so some are large) is finite."""
    s = mi.load_dict(dict(SPHERE))
    params = mi.traverse(s)
    dr.enable_grad(params["a"])
    params.update()

    def pole_rays():
        ray = mi.Ray3f(mi.Point3f(0, 0, [-3, 3, 0]), mi.Vector3f(0, 0, [1, -1, 1]))
        dr.enable_grad(ray.o, ray.d)
        return ray, s.ray_intersect(ray, mi.RayFlags.All | mi.RayFlags.dNGdUV)

    ray, si = pole_rays()
    dr.forward(params["a"])
    assert np.allclose(dr.grad(si.t), [-1, -1, 1], atol=1e-5)

    ray, si = pole_rays()
    fields = [si.t, si.p, si.n, si.uv, si.dp_du, si.dp_dv, si.dn_du, si.dn_dv,
              si.sh_frame.s, si.sh_frame.t]
    loss = sum(dr.sum(f) if isinstance(f, mi.Float) else dr.sum(dr.sum(f)) for f in fields)
    dr.backward(loss)
    for g in (dr.grad(params["a"]), dr.grad(ray.o), dr.grad(ray.d)):
        assert np.all(np.isfinite(np.array(g)))


def live_variables(capfd):
    """How many Dr.Jit variables are alive (dr.whos lists one per line)."""
    import gc
    gc.collect()
    capfd.readouterr()
    dr.whos()
    return sum(1 for line in capfd.readouterr().out.splitlines() if line.strip()[:1].isdigit())


def test_interaction_leaks_no_variables(variant_llvm, capfd):
    """An interaction leaves no Dr.Jit variable behind: the expression programs'
    temporaries are freed (a computed goto skips destructors, so the threaded
    evaluator used to keep ~144 per call, and with them the recorded calls)."""
    scene = mi.load_dict({"type": "scene", "torus": dict(TORUS)})
    o, d = oblique_torus_rays(100, seed=14)
    ray = mi_rays(o, d)
    dr.eval(ray)
    before = live_variables(capfd)
    for flags in (mi.RayFlags.All, mi.RayFlags.All | mi.RayFlags.dNGdUV):
        si = scene.ray_intersect(ray, flags, True)
        dr.eval(si)
        del si
    assert live_variables(capfd) - before == 0


@pytest.mark.parametrize("integrator", ["prb", "prb_projective"])
def test_symbolic_loops_differentiate_the_surface(integrator):
    """prb and prb_projective (symbolic loops) give d(mean image)/dR of the torus;
    the same estimator with evaluated loops (dr.JitFlag.SymbolicLoops off) is the
    reference: equal to 1e-5 relative (measured: identical). prb_projective without
    guiding: its default octree guiding of indirect visibility costs minutes on this
    shape (docs/differentiable.md)."""
    extra = ', "guiding": "none"' if integrator == "prb_projective" else ""
    code = textwrap.dedent(f"""
        import sys, drjit as dr, mitsuba as mi, vecsurf
        from vecsurf.truth import TORUS
        mi.set_variant("llvm_ad_rgb")
        dr.set_flag(dr.JitFlag.SymbolicLoops, sys.argv[1] == "symbolic")
        scene = mi.load_dict({{"type": "scene",
            "integrator": {{"type": "{integrator}", "max_depth": 3{extra}}},
            "sensor": {{"type": "perspective", "fov": 40,
                "to_world": mi.ScalarTransform4f().look_at([0, -5, 2], [0, 0, 0], [0, 0, 1]),
                "film": {{"type": "hdrfilm", "width": 16, "height": 16,
                          "rfilter": {{"type": "box"}}, "sample_border": True}}}},
            "emitter": {{"type": "constant"}}, "torus": dict(TORUS)}})
        params = mi.traverse(scene)
        dr.enable_grad(params["torus.R"]); params.update()
        dr.backward(dr.mean(mi.render(scene, params, spp=4)))
        print("GRAD", dr.grad(params["torus.R"])[0])
    """)
    grads = []
    for mode in ("symbolic", "evaluated"):
        r = subprocess.run([sys.executable, "-c", code, mode], capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        grads.append(float(r.stdout.split("GRAD")[1]))
    assert np.isfinite(grads[0]) and abs(grads[0]) > 1e-4
    assert abs(grads[0] - grads[1]) <= 1e-5 * abs(grads[1])
