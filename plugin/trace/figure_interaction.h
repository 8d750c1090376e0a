/*
    figure_interaction.h -- the surface interaction at a parameter point of a
    figure, on the variant's own types (JIT arrays in llvm_*, floats in
    scalar_*): F and its derivatives from the expression programs or the
    Bezier patches, the normal (the limit normal at a pole), uv, dp_du/dp_dv
    and dn_du/dn_dv as the ray flags ask. The shape (vectorsurface.cpp)
    calls it for hits, sampled positions and eval_parameterization.

    In *_ad_* variants a hit is attached to the AD graph with respect to the
    ray and theta (to_world and the named constants) by implicit
    differentiation at the root that the detached search found (hit()).
*/

#pragma once

#include <mitsuba/core/transform.h>
#include <mitsuba/render/interaction.h>

#include "surfaces/surface.h"

NAMESPACE_BEGIN(mitsuba)

template <typename Float, typename Spectrum> class FigureInteraction {
public:
    MI_IMPORT_TYPES(Shape)

    /// What the shape's parameters say about the interaction.
    struct Options {
        bool flip_normals = false;
        bool compute_all = false;  ///< every field whatever the ray flags ask (benchmarks)
    };

    /// theta: what F depends on besides (u, v): the object to world transform
    /// and the figure's named constants (the programs' parameters), as the
    /// shape holds them (attached when they carry gradients).
    struct Theta {
        const AffineTransform4f &to_world;
        const std::vector<Float> &constants;

        bool grad_enabled() const {
            bool any = dr::grad_enabled(to_world.matrix);
            for (const Float &c : constants) any |= dr::grad_enabled(c);
            return any;
        }
    };

    /// F_u, F_v and N = F_u x F_v at a parameter point, in world space.
    struct Tangents {
        Vector3f fu, fv, N;
    };

    /// A surface's parameter ranges as the interaction reads them (see upload).
    struct Ranges {
        Float u_lo, u_hi, v_lo, v_hi, u_min, v_min, su, sv;
    };

    /// A point of the figure in parameters: (u, v) of `surface`.
    struct ParameterPoint {
        Float u, v;
        UInt32 surface;
        Ranges R;
    };

    /// F and its derivatives at a parameter point, in world space.
    struct WorldJets {
        Point3f p;
        Vector3f fu, fv, fuu, fuv, fvv;
    };

    /// Per surface, what the interaction reads: the parameter ranges (and
    /// floats that lie inside them), and a patch's control points.
    void upload(const std::vector<vecsurf::Surface> &surfaces) {
        m_surfaces = &surfaces;
        m_has_singular = false;
        for (const auto &s : surfaces) m_has_singular |= find_singular(s);
        size_t n = surfaces.size();
        m_ranges.assign(RangeFields * n, 0.f);
        for (size_t k = 0; k < n; ++k) {
            const vecsurf::Surface &s = surfaces[k];
            float *r = &m_ranges[RangeFields * k];
            auto inside = [](double lo, double hi, float &flo, float &fhi) {
                flo = (float) lo;
                fhi = (float) hi;
                if ((double) flo < lo) flo = std::nextafter(flo, fhi);
                if ((double) fhi > hi) fhi = std::nextafter(fhi, flo);
            };
            inside(s.u_min, s.u_max, r[0], r[1]);
            inside(s.v_min, s.v_max, r[2], r[3]);
            r[4] = (float) s.u_min;
            r[5] = (float) s.v_min;
            r[6] = (float) (s.u_max - s.u_min);
            r[7] = (float) (s.v_max - s.v_min);
        }
        m_has_patches = m_has_expressions = m_rational = false;
        for (const auto &s : surfaces) {
            (s.is_patch ? m_has_patches : m_has_expressions) = true;
            m_rational |= s.is_patch && s.patch.rational;
        }
        m_is_patches = m_has_patches && !m_has_expressions;
        if (m_has_patches) {
            // The interaction evaluates every patch at the highest degree, in
            // homogeneous coordinates if one is rational: degree elevation is
            // exact, and one traced evaluation serves all. A surface that is
            // not a patch keeps the point (0, 0, 0) of weight 1.
            m_deg_u = m_deg_v = 1;
            for (const auto &s : surfaces)
                if (s.is_patch) {
                    m_deg_u = std::max(m_deg_u, s.patch.deg_u);
                    m_deg_v = std::max(m_deg_v, s.patch.deg_v);
                }
            const int D = m_rational ? 4 : 3;
            size_t points = (size_t) (m_deg_u + 1) * (m_deg_v + 1), stride = control_stride();
            m_control.assign(stride * n, 0.0);
            for (size_t k = 0; k < n; ++k) {
                double *c = m_control.data() + stride * k;
                if (!surfaces[k].is_patch) {
                    if (D == 4)
                        for (size_t q = 0; q < points; ++q) c[4 * q + 3] = 1.0;
                    continue;
                }
                vecsurf::BezierPatch e = vecsurf::elevate(surfaces[k].patch, m_deg_u, m_deg_v);
                for (size_t q = 0; q < points; ++q)
                    for (int a = 0; a < D; ++a)
                        c[D * q + a] = a < e.dim() ? e.control[e.dim() * q + a] : 1.0;
            }
        }
        if constexpr (dr::is_jit_v<Float>) {  // (one ray at a time reads the vectors)
            m_ranges_buf = dr::load<FloatBuffer>(m_ranges.data(), m_ranges.size());
            if (m_has_patches)
                m_control_buf = dr::load<Float64Buffer>(m_control.data(), m_control.size());
        }
    }

    size_t surface_count() const { return m_surfaces->size(); }
    bool is_patches() const { return m_is_patches; }
    int degree_u() const { return m_deg_u; }
    int degree_v() const { return m_deg_v; }

    Ranges ranges_of(const UInt32 &surface, Mask active) const {
        Ranges R;
        Float *f[RangeFields] = { &R.u_lo, &R.u_hi, &R.v_lo, &R.v_hi,
                                  &R.u_min, &R.v_min, &R.su, &R.sv };
        if (surface_count() == 1) {
            for (size_t k = 0; k < RangeFields; ++k) *f[k] = m_ranges[k];
        } else if constexpr (dr::is_jit_v<Float>) {
            // one packet load per lane (RangeFields is Dr.Jit's packet width)
            auto r = dr::gather<dr::Array<Float, RangeFields>>(m_ranges_buf, surface, active);
            for (size_t k = 0; k < RangeFields; ++k) *f[k] = r[k];
        } else {
            for (size_t k = 0; k < RangeFields; ++k)
                *f[k] = m_ranges[(size_t) surface * RangeFields + k];
        }
        return R;
    }

    /// Everything the ray flags ask for at the parameter point q (inside its
    /// ranges), for `shape` placed by theta; t is left to the caller.
    SurfaceInteraction3f at(const ParameterPoint &q, uint32_t ray_flags, const Theta &theta,
                            const Options &opt, const Shape *shape, Mask active) const {
        // Only what the flags ask for (uv always: pdf_position reads it);
        // compute_all is for benchmarks that measure what this saves
        bool need_dn = opt.compute_all || has_flag(ray_flags, RayFlags::dNSdUV) ||
                       has_flag(ray_flags, RayFlags::dNGdUV);
        bool need_dp = need_dn || has_flag(ray_flags, RayFlags::dPdUV) ||
                       has_flag(ray_flags, RayFlags::ShadingFrame);  // built from dp_du
        const Float &u = q.u, &v = q.v;
        const UInt32 &surface = q.surface;
        const Ranges &R = q.R;
        WorldJets J = need_dn ? world_jets<2>(u, v, surface, theta, active)
                              : world_jets<1>(u, v, surface, theta, active);

        Vector3f N = normal_direction(u, v, surface, R, J, theta, active);
        Float inv_len = dr::rcp(dr::norm(N));
        Normal3f n(N * inv_len);
        if (opt.flip_normals)
            n = -n;

        // si.uv: (u, v) scaled to [0, 1]; a figure of N surfaces lays them side
        // by side along u (surface k in [k/N, (k+1)/N]), so d/du_uv = N su d/du
        ScalarFloat count = (ScalarFloat) surface_count();
        Float su = R.su * count, sv = R.sv;

        SurfaceInteraction3f si = dr::zeros<SurfaceInteraction3f>();
        si.p = J.p;
        si.n = n;
        si.sh_frame.n = n;
        si.uv = to_uv(u, v, surface, R);
        if (need_dp) {
            si.dp_du = J.fu * su;
            si.dp_dv = J.fv * sv;
        }
        if (need_dn) {
            // Weingarten: d(N/|N|) = (dN - n (n . dN)) / |N|, with dN from F_uu, F_uv, F_vv
            Vector3f n_raw = N * inv_len;
            Vector3f Nu = dr::cross(J.fuu, J.fv) + dr::cross(J.fu, J.fuv),
                     Nv = dr::cross(J.fuv, J.fv) + dr::cross(J.fu, J.fvv);
            Vector3f dn_du = (Nu - n_raw * dr::dot(n_raw, Nu)) * inv_len * su,
                     dn_dv = (Nv - n_raw * dr::dot(n_raw, Nv)) * inv_len * sv;
            ScalarFloat s = opt.flip_normals ? -1.f : 1.f;
            si.dn_du = dn_du * s;
            si.dn_dv = dn_dv * s;
        }
        si.prim_index = surface;
        si.shape = shape;
        si.instance = nullptr;
        return si;
    }

    /// The interaction at a hit of the detached search: t0 along the ray, at
    /// the parameter point q. In *_ad_* variants, when the ray or theta carry
    /// gradients, it is attached to them as the ray flags say (attached_hit);
    /// otherwise, and in the other variants, nothing is computed beyond at().
    SurfaceInteraction3f hit(const Ray3f &ray, const Float &t0, const ParameterPoint &q,
                             uint32_t ray_flags, const Theta &theta, const Options &opt,
                             const Shape *shape, Mask active) const {
        if constexpr (dr::is_diff_v<Float>) {
            if (theta.grad_enabled() || dr::grad_enabled(ray.o, ray.d))
                return attached_hit(ray, t0, q, ray_flags, theta, opt, shape, active);
        }
        SurfaceInteraction3f si = at(q, ray_flags, theta, opt, shape, active);
        si.t = dr::select(active, t0, dr::Infinity<Float>);
        return si;
    }

    /// Mitsuba's differential_motion: the point of fixed uv moving with theta
    /// (its value stays p).
    Point3f motion(const Point2f &uv, const Point3f &p, const Theta &theta, Mask active) const {
        ParameterPoint q = from_uv(dr::detach(uv), active);
        return dr::replace_grad(p, world_jets<1>(q.u, q.v, q.surface, theta, active).p);
    }

    /// F and its derivatives in world space, on the variant's own types.
    template <int Order>
    WorldJets world_jets(const Float &u, const Float &v, const UInt32 &surface,
                         const Theta &theta, Mask active) const {
        using J = vecsurf::Jet<Float, Order, vecsurf::DrMath<Float>>;
        J out[3];
        bool first = true;  // out holds nothing yet
        auto take = [&](const J o[3], const Mask &here) {
            for (int a = 0; a < 3; ++a) {
                if (first) { out[a] = o[a]; continue; }
                out[a].v = dr::select(here, o[a].v, out[a].v);
                out[a].du = dr::select(here, o[a].du, out[a].du);
                out[a].dv = dr::select(here, o[a].dv, out[a].dv);
                if constexpr (Order == 2) {
                    out[a].uu = dr::select(here, o[a].uu, out[a].uu);
                    out[a].uv = dr::select(here, o[a].uv, out[a].uv);
                    out[a].vv = dr::select(here, o[a].vv, out[a].vv);
                }
            }
            first = false;
        };
        const auto &S = *m_surfaces;
        bool scalar_patch = false;  // one ray at a time: evaluate only its surface's kind
        if constexpr (!dr::is_jit_v<Float>) scalar_patch = S[(size_t) surface].is_patch;
        if (m_has_patches && (dr::is_jit_v<Float> || scalar_patch)) {
            // Bernstein sums in double: near a collapsed edge F_v is a small
            // difference of large terms
            using J64 = vecsurf::Jet<Float64, Order, vecsurf::DrMath<Float64>>;
            J64 o64[3];
            const int D = m_rational ? 4 : 3;
            const uint32_t stride = (uint32_t) control_stride();
            // A figure of several patches: its control points in packets of
            // eight, one load per lane each (PacketOps), not a gather per value
            std::vector<Float64> packet;
            if constexpr (dr::is_jit_v<Float>) {
                if (surface_count() > 1) {
                    UInt32 first = surface * (stride / ControlPacket);
                    for (uint32_t j = 0; j < stride / ControlPacket; ++j) {
                        auto c = dr::gather<dr::Array<Float64, ControlPacket>>(m_control_buf, first + j, active);
                        for (size_t i = 0; i < ControlPacket; ++i) packet.push_back(c[i]);
                    }
                }
            }
            auto P = [&](int k, int a) -> Float64 {
                const size_t i = (size_t) (D * k + a);
                if constexpr (!dr::is_jit_v<Float>)
                    return m_control[(size_t) surface * stride + i];
                else
                    return surface_count() == 1 ? Float64(m_control[i]) : packet[i];
            };
            vecsurf::evaluate_patch<Order, Float64>(m_deg_u, m_deg_v, m_rational, P, Float64(u),
                                                    Float64(v), o64);
            J o[3];
            for (int a = 0; a < 3; ++a) {
                o[a].v = Float(o64[a].v);
                o[a].du = Float(o64[a].du);
                o[a].dv = Float(o64[a].dv);
                if constexpr (Order == 2) {
                    o[a].uu = Float(o64[a].uu);
                    o[a].uv = Float(o64[a].uv);
                    o[a].vv = Float(o64[a].vv);
                }
            }
            take(o, true);
        }
        if (m_has_expressions && !scalar_patch) {
            // Expression surfaces; a figure of several evaluates each and selects
            for (size_t k = 0; k < surface_count(); ++k) {
                if (S[k].is_patch) continue;
                const vecsurf::Program &program = S[k].program;
                J o[3];
                const Float *params = theta.constants.data();
                if constexpr (dr::is_jit_v<Float>) {
                    std::vector<J> regs(program.size());
                    vecsurf::evaluate<Order, vecsurf::DrMath<Float>>(program, u, v, regs.data(), o,
                                                                     vecsurf::Pass::All, params);
                } else {
                    if (surface_count() > 1 && surface != (uint32_t) k) continue;
                    thread_local std::vector<J> regs;  // no allocation per interaction
                    if (regs.size() < program.size()) regs.resize(program.size());
                    vecsurf::evaluate<Order, vecsurf::DrMath<Float>>(program, u, v, regs.data(), o,
                                                                     vecsurf::Pass::All, params);
                }
                take(o, surface == (uint32_t) k);
            }
        }
        const AffineTransform4f &M = theta.to_world;
        WorldJets w;
        w.p = M * Point3f(out[0].v, out[1].v, out[2].v);
        w.fu = M * Vector3f(out[0].du, out[1].du, out[2].du);
        w.fv = M * Vector3f(out[0].dv, out[1].dv, out[2].dv);
        if constexpr (Order == 2) {
            w.fuu = M * Vector3f(out[0].uu, out[1].uu, out[2].uu);
            w.fuv = M * Vector3f(out[0].uv, out[1].uv, out[2].uv);
            w.fvv = M * Vector3f(out[0].vv, out[1].vv, out[2].vv);
        }
        return w;
    }

    /// (u, v) of `surface` mapped to the shape's uv: [0, 1]^2 for one surface; a
    /// figure of N lays them side by side along u (surface k in [k/N, (k+1)/N]).
    Point2f to_uv(const Float &u, const Float &v, const UInt32 &surface, const Ranges &R) const {
        ScalarFloat count = (ScalarFloat) surface_count();
        return Point2f((Float(surface) + (u - R.u_min) / R.su) / count, (v - R.v_min) / R.sv);
    }

    /// The point of `surface` at the fractions (su, sv) of its ranges, inside
    /// them: single-precision rounding may carry u_min + su (u_max - u_min)
    /// past the end of a range (float(pi) > pi), where F_u x F_v can turn around.
    ParameterPoint point(const UInt32 &surface, const Float &su, const Float &sv,
                         Mask active) const {
        ParameterPoint q;
        q.surface = surface;
        q.R = ranges_of(surface, active);
        q.u = dr::clip(q.R.u_min + su * q.R.su, q.R.u_lo, q.R.u_hi);
        q.v = dr::clip(q.R.v_min + sv * q.R.sv, q.R.v_lo, q.R.v_hi);
        return q;
    }

    /// The inverse of to_uv, inside the parameter ranges.
    ParameterPoint from_uv(const Point2f &uv, Mask active) const {
        ScalarFloat n = (ScalarFloat) surface_count();
        Float x = dr::clip(uv.x(), 0.f, 1.f) * n;
        UInt32 surface = UInt32(dr::clip(dr::floor(x), 0.f, n - 1.f));
        return point(surface, x - Float(surface), dr::clip(uv.y(), 0.f, 1.f), active);
    }

    /// F_u x F_v (not normalized); where it vanishes, the limit normal (see tangents).
    Vector3f normal_direction(const Float &u, const Float &v, const UInt32 &surface,
                              const Ranges &R, const WorldJets &J, const Theta &theta,
                              Mask active) const {
        return tangents(u, v, surface, R, J, theta, active).N;
    }

    /// F_u, F_v and N = F_u x F_v from the jets J at (u, v); where N vanishes
    /// (a pole, a collapsed patch edge), all three a hair inside the parameter
    /// rectangle: N is then the limit normal, and (F_u, F_v) a chart that the
    /// implicit step can invert.
    Tangents tangents(const Float &u, const Float &v, const UInt32 &surface, const Ranges &R,
                      const WorldJets &J, const Theta &theta, Mask active) const {
        Tangents T{ J.fu, J.fv, dr::cross(J.fu, J.fv) };
        if (!m_has_singular)
            return T;
        const Vector3f &N = T.N;
        Float a2 = dr::squared_norm(J.fu), b2 = dr::squared_norm(J.fv);
        const ScalarFloat ratio2 = (ScalarFloat) (vecsurf::SingularRatio * vecsurf::SingularRatio),
                          length2 = (ScalarFloat) (vecsurf::SingularLengthFloat *
                                                   vecsurf::SingularLengthFloat);
        Mask singular = dr::squared_norm(N) <= ratio2 * a2 * b2 ||
                        dr::minimum(a2, b2) <= length2 * dr::maximum(a2, b2);
        if constexpr (!dr::is_jit_v<Float>) {
            if (dr::none(singular))
                return T;  // one ray at a time: evaluate F again only at a pole
        }
        Float eps_u = (ScalarFloat) vecsurf::SingularNudge * R.su,
              eps_v = (ScalarFloat) vecsurf::SingularNudge * R.sv;
        Float cu = R.u_min + 0.5f * R.su, cv = R.v_min + 0.5f * R.sv;
        Float u2 = u + dr::select(u < cu, eps_u, -eps_u),
              v2 = v + dr::select(v < cv, eps_v, -eps_v);
        WorldJets K = world_jets<1>(u2, v2, surface, theta, active);
        return { dr::select(singular, K.fu, T.fu), dr::select(singular, K.fv, T.fv),
                 dr::select(singular, dr::cross(K.fu, K.fv), N) };
    }

private:
    /// Below this |cos| between the ray and the normal, a grazing hit's
    /// derivatives are taken at it: large, never infinite.
    static constexpr float MinCosine = 1e-6f;

    /** The hit attached by implicit differentiation. The detached root
        (t0, u0, v0) satisfies G = F(u0, v0; theta) - o - t0 d = 0; one Newton
        step from it, with G on attached inputs, has the root's exact first
        derivatives with respect to o, d and theta, and the values stay those
        of the search (replace_grad). The step's matrix [d, -F_u, -F_v] is
        detached: its own derivatives multiply G, which is zero at the root.
        RayFlags as on Mitsuba's shapes: DetachShape drops theta's gradients
        (the ray keeps its own); FollowShape glues the point to the surface:
        (u, v) fixed, F moving with theta, t following the point. */
    SurfaceInteraction3f attached_hit(const Ray3f &ray, const Float &t0, const ParameterPoint &q,
                                      uint32_t ray_flags, const Theta &theta, const Options &opt,
                                      const Shape *shape, Mask active) const {
        AffineTransform4f M0 = dr::detach(theta.to_world);
        std::vector<Float> c0;
        for (const Float &c : theta.constants) c0.push_back(dr::detach(c));
        const Theta fixed{ M0, c0 };
        const Theta &th = has_flag(ray_flags, RayFlags::DetachShape) ? fixed : theta;

        if (has_flag(ray_flags, RayFlags::FollowShape)) {
            SurfaceInteraction3f si = at(q, ray_flags, th, opt, shape, active);
            Float t = dr::replace_grad(t0, dr::norm(si.p - ray.o) / dr::norm(ray.d));
            si.t = dr::select(active, t, dr::Infinity<Float>);
            return si;
        }

        WorldJets J0 = world_jets<1>(q.u, q.v, q.surface, fixed, active);
        Tangents T = tangents(q.u, q.v, q.surface, q.R, J0, fixed, active);
        Vector3f d = dr::detach(ray.d);
        Vector3f G = world_jets<1>(q.u, q.v, q.surface, th, active).p - ray.o - t0 * ray.d;

        // dt along the normal (the limit normal at a pole): N.G / N.d
        Float nd = dr::dot(T.N, d), floor = MinCosine * dr::norm(T.N) * dr::norm(d);
        Float dt = dr::dot(T.N, G) / dr::select(dr::abs(nd) > floor, nd, dr::copysign(floor, nd));

        // (du, dv) from the rest, in the tangent plane: F_u du + F_v dv = dt d - G,
        // by the chart's normal equations (the chart a hair inside a pole is
        // regular; the floor only keeps a fold, F_u || F_v, finite)
        Vector3f w = dt * d - G;
        Float a = dr::squared_norm(T.fu), b = dr::dot(T.fu, T.fv), c = dr::squared_norm(T.fv);
        Float det = dr::maximum(dr::squared_norm(T.N), 1e-12f * a * c + dr::Smallest<Float>);
        Float wu = dr::dot(T.fu, w), wv = dr::dot(T.fv, w);

        ParameterPoint p = q;
        p.u = dr::replace_grad(q.u, (c * wu - b * wv) / det);
        p.v = dr::replace_grad(q.v, (a * wv - b * wu) / det);
        Float t = dr::replace_grad(t0, dt);
        SurfaceInteraction3f si = at(p, ray_flags, th, opt, shape, active);
        // The point's derivatives from the ray itself: exact, and free of the
        // chart, whose v is undefined at a pole
        si.p = dr::replace_grad(si.p, ray(t));
        si.t = dr::select(active, t, dr::Infinity<Float>);
        return si;
    }

    /// Control values per packet load (Dr.Jit's widest on LLVM), and per
    /// surface in m_control: D (m + 1)(n + 1), rounded up to whole packets.
    static constexpr size_t ControlPacket = 8;
    size_t control_stride() const {
        size_t values = (size_t) (m_rational ? 4 : 3) * (m_deg_u + 1) * (m_deg_v + 1);
        return (values + ControlPacket - 1) / ControlPacket * ControlPacket;
    }

    using FloatBuffer = DynamicBuffer<Float>;
    using Float64Buffer = DynamicBuffer<Float64>;

    /// Floats per surface in m_ranges: u_lo, u_hi, v_lo, v_hi (floats inside
    /// the ranges), u_min, v_min, u_max - u_min, v_max - v_min.
    static constexpr size_t RangeFields = 8;

    /// Does F_u x F_v vanish somewhere (poles, apices, collapsed patch edges)?
    static bool find_singular(const vecsurf::Surface &s) {
        const int G = s.is_patch ? 17 : 129;
        for (int i = 0; i < G; ++i)
            for (int j = 0; j < G; ++j) {
                vecsurf::SurfacePoint p = s.eval(s.u_min + (s.u_max - s.u_min) * i / (G - 1),
                                                 s.v_min + (s.v_max - s.v_min) * j / (G - 1));
                if (vecsurf::is_singular(p.fu, p.fv)) return true;
            }
        return false;
    }


    const std::vector<vecsurf::Surface> *m_surfaces = nullptr;
    bool m_has_singular = false;
    std::vector<float> m_ranges;
    std::vector<double> m_control;   ///< patches elevated to (m_deg_u, m_deg_v), one slot per surface
    FloatBuffer m_ranges_buf;      ///< m_ranges and m_control on the device (vector variants)
    Float64Buffer m_control_buf;
    bool m_is_patches = false;     ///< patches only (a BPT file)
    bool m_has_patches = false, m_has_expressions = false;
    bool m_rational = false;       ///< m_control is homogeneous (x w, y w, z w, w)
    int m_deg_u = 0, m_deg_v = 0;
};

NAMESPACE_END(mitsuba)
