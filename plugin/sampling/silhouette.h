/*
    silhouette.h -- the visibility silhouettes of a figure: what Mitsuba's
    projective integrators (direct_projective, prb_projective) sample for the
    gradients of visibility, the curves where what a ray sees jumps as the
    surface moves.

    - Interior silhouettes, where a ray grazes the smooth surface: a point p
      and a tangent direction d. Their local boundary term is the normal
      curvature |k_n(d)| = |n . F_dd| (d = a F_u + b F_v, F_dd = a^2 F_uu +
      2 a b F_uv + b^2 F_vv); the boundary normal points to the side that
      rays along d miss, away from where the surface bends (-sign(k_n) n);
      the silhouette curve runs along the direction conjugate to d.
    - Perimeter silhouettes, along the edges of a surface's parameter
      rectangle that are neither wrapped, nor collapsed to a point, nor shared
      with another edge of the figure (a Moebius strip's glued ends, the
      common border of two patches): there every direction is a boundary,
      its term |d x t| (t the edge's tangent), its normal d x t turned away
      from the surface.

    For indirect visibility (sample_silhouette): interior points by area
    from the table of cells (area_sampling.h) with d uniform in the tangent
    plane; perimeter points uniform in the parameter of pieces of the edges
    picked by length, with d uniform on the sphere. The densities are exact.

    For primary visibility (precompute_silhouette, then
    sample_precomputed_silhouette): the interior silhouette seen from V is the
    contour g = n . (F - V) / |F - V| = 0. It is found on a grid of each
    surface's parameters as chords between points of the contour
    (silhouette_curves.h, which also finds the perimeter edges).
    A sample along a chord is carried onto the contour by Newton's method
    across the chord; its density per unit length of the contour is exact,
    1 / |dp/ds| for the chord parameter s. The perimeter pieces follow the
    chords in the list.

    A sample holds the shape's uv in ss.uv and UVPrimIndex in ss.prim_index:
    compute_surface_interaction then reads prim_uv as that uv (the integrators
    build the interaction of a silhouette point so), and differential_motion
    reads si.uv. A perimeter sample keeps its piece in the low bits.
*/

#pragma once

#include <mitsuba/core/warp.h>
#include <mitsuba/render/shape.h>

#include "sampling/area_sampling.h"
#include "trace/figure_interaction.h"
#include "sampling/silhouette_curves.h"
#include "surfaces/surface.h"

#include <algorithm>
#include <cmath>
#include <vector>

NAMESPACE_BEGIN(mitsuba)

template <typename Float, typename Spectrum> class FigureSilhouettes {
public:
    MI_IMPORT_TYPES(Shape)
    using Interaction = FigureInteraction<Float, Spectrum>;
    using Theta = typename Interaction::Theta;
    using ParameterPoint = typename Interaction::ParameterPoint;
    using WorldJets = typename Interaction::WorldJets;

    /// ss.prim_index of every sample: prim_uv is the shape's uv.
    static constexpr uint32_t UVPrimIndex = 0x80000000u;

    /// After every build: the perimeter edges and their pieces.
    void upload(const std::vector<vecsurf::Surface> &surfaces, const Interaction &interaction,
                const AreaSampler<Float, Spectrum> &area) {
        m_surfaces = &surfaces;
        m_interaction = &interaction;
        m_area = &area;
        vecsurf::Vec3 lo, hi;
        double diag = vecsurf::figure_bounds(surfaces, lo, hi) ? vecsurf::norm(hi - lo) : 0;
        std::vector<uint32_t> flags(surfaces.size(), 0);
        m_pieces = {};
        const int P = surfaces.size() > 1 ? 16 : 64;
        auto piece = [P](const vecsurf::Surface &S, int e, int i, int end) {
            return vecsurf::edge_point(S, e, (double) (i + end) / P);
        };
        std::vector<double> length(P);
        // A CAD part's silhouettes are not handed out yet (docs/cad.md): its
        // perimeter is the trims', and interior points would need the inverse
        // of the trimmed area table
        m_trimmed = false;
        for (const auto &S : surfaces) m_trimmed |= (bool) S.trim;
        for (size_t k = 0; k < surfaces.size() && !m_trimmed; ++k) {
            const vecsurf::Surface &S = surfaces[k];
            flags[k] = (S.wrap_u ? WrapU : 0u) | (S.wrap_v ? WrapV : 0u);
            for (int e = 0; e < 4; ++e) {
                if (!vecsurf::is_perimeter(surfaces, k, e, 1e-7 * diag)) continue;
                double total = 0;
                for (int i = 0; i < P; ++i)
                    total += length[i] = vecsurf::edge_length(S, e, piece(S, e, i, 0),
                                                              piece(S, e, i, 1));
                // An edge shorter than detect_edges' point (1e-9 of the box) that
                // is no pole has no silhouette to sample; with only such edges the
                // table of pieces would have no mass
                if (!(total > 1e-9 * diag) || !std::isfinite(total)) continue;
                flags[k] |= 1u << e;
                for (int i = 0; i < P; ++i)
                    m_pieces.push(k, (uint32_t) e, piece(S, e, i, 0), piece(S, e, i, 1), length[i]);
            }
        }
        m_pieces.upload();
        m_flags = dr::load<DynamicBuffer<UInt32>>(flags.data(), flags.size());
        m_piece_distr = m_pieces.size() ? DiscreteDistribution<Float>(m_pieces.weight.data(),
                                                                       m_pieces.size())
                                        : DiscreteDistribution<Float>();
    }

    /// Mitsuba's DiscontinuityFlags of the figure.
    uint32_t types() const {
        if (m_trimmed) return 0u;
        return (uint32_t) DiscontinuityFlags::InteriorType |
               (m_pieces.size() ? (uint32_t) DiscontinuityFlags::PerimeterType : 0u);
    }

    /** The ShapeType under which Mitsuba's projective integrators project a
        guiding ray's hit onto the silhouette (ProjectOperation in Mitsuba's
        python/ad/projective.py picks the routine by type): Sphere's calls
        primitive_silhouette_projection for interior silhouettes, Cylinder's
        for interior and perimeter ones. A shape of no listed type gets no
        projection, and the octree guiding of indirect visibility then finds
        no sample. On the CPU nothing else reads the type beyond is_mesh(),
        is_instance() and the like, which both leave false. */
    ShapeType projection_type() const {
        return m_pieces.size() ? ShapeType::Cylinder : ShapeType::Sphere;
    }

    size_t piece_count() const { return m_pieces.size(); }
    bool trimmed() const { return m_trimmed; }

    /// A boundary segment for a point of [0, 1]^3 (sample_silhouette).
    SilhouetteSample3f sample(const Point3f &sample, uint32_t flags, const Theta &theta,
                              const Shape *shape, Mask active) const {
        if (has_flag(flags, DiscontinuityFlags::InteriorType)) {
            auto [q, cell_pmf] = m_area->sample(*m_interaction, Point2f(sample.y(), sample.z()),
                                                active);
            Local L = local(q, theta, active);
            Vector3f d = warp::interval_to_tangent_direction(L.n, sample.x());
            SilhouetteSample3f ss = interior(q, L, d, shape, active);
            ss.pdf = m_area->density(cell_pmf, q, L.J.fu, L.J.fv) * dr::InvTwoPi<ScalarFloat>;
            ss.flags = flags;
            return finite_or_empty(ss, true);
        }
        if (!has_flag(flags, DiscontinuityFlags::PerimeterType) || m_pieces.size() == 0)
            return dr::zeros<SilhouetteSample3f>();
        auto [piece, x, pmf] = m_piece_distr.sample_reuse_pmf(sample.x(), active);
        Segment s = m_pieces.gather(piece, active);
        ParameterPoint q = s.at(*m_interaction, x, active);
        Vector3f d = warp::square_to_uniform_sphere(Point2f(sample.y(), sample.z()));
        auto [ss, speed] = perimeter(q, s, d, theta, shape, active);
        ss.prim_index = UVPrimIndex | piece;
        ss.pdf = pmf / speed * dr::InvFourPi<ScalarFloat>;
        ss.flags = flags;
        return finite_or_empty(ss, true);
    }

    /// The point of [0, 1]^3 that sample() maps to ss.
    Point3f invert(const SilhouetteSample3f &ss, const Theta &theta, Mask active) const {
        ParameterPoint q = m_interaction->from_uv(ss.uv, active);
        WorldJets J = m_interaction->template world_jets<1>(q.u, q.v, q.surface, theta, active);
        Normal3f n = dr::normalize(
            m_interaction->normal_direction(q.u, q.v, q.surface, q.R, J, theta, active));
        Point2f cell = m_area->invert(q, active);
        Point3f result(warp::tangent_direction_to_interval(n, ss.d), cell.x(), cell.y());
        if (m_pieces.size() == 0)
            return result;
        Mask is_perimeter = active && has_flag(ss.discontinuity_type,
                                               DiscontinuityFlags::PerimeterType);
        UInt32 piece = ss.prim_index & ~UVPrimIndex;
        Segment s = m_pieces.gather(piece, is_perimeter);
        Float pmf = m_piece_distr.eval_pmf_normalized(piece, is_perimeter);
        Float x = m_piece_distr.eval_cdf_normalized(piece, is_perimeter) - pmf +
                  s.fraction(q) * pmf;
        Point2f dir = warp::uniform_sphere_to_square(ss.d);
        return dr::select(is_perimeter, Point3f(x, dir.x(), dir.y()), result);
    }

    /// The silhouette seen from `viewpoint` next to the point si
    /// (primitive_silhouette_projection): the contour reached from si.uv by
    /// Newton's method along the surface gradient of g, or the nearest
    /// perimeter edge of si's surface.
    SilhouetteSample3f project(const Point3f &viewpoint, const SurfaceInteraction3f &si,
                               uint32_t flags, const Theta &theta, const Shape *shape,
                               Mask active) const {
        ParameterPoint q = m_interaction->from_uv(dr::detach(si.uv), active);
        SilhouetteSample3f ss = dr::zeros<SilhouetteSample3f>();
        if (has_flag(flags, DiscontinuityFlags::InteriorType)) {
            Mask found = to_contour(q, true, Vector2f(0.f), viewpoint, GradientSteps, theta, active);
            Local L = local(q, theta, active);
            ss = interior(q, L, dr::normalize(L.J.p - viewpoint), shape, found);
        } else if (has_flag(flags, DiscontinuityFlags::PerimeterType) && m_pieces.size()) {
            auto [s, found] = nearest_edge(q, active);
            ParameterPoint e = s.at(*m_interaction, s.fraction(q), active);
            WorldJets J = m_interaction->template world_jets<1>(e.u, e.v, e.surface, theta, active);
            ss = perimeter(e, s, dr::normalize(J.p - viewpoint), theta, shape, found).first;
        }
        ss.flags = flags;
        return finite_or_empty(ss, false);
    }

    /// The silhouette seen from `viewpoint` as chords of the contour and the
    /// perimeter pieces (precompute_silhouette): their indices and lengths.
    /// They are kept for the sample_precomputed calls that follow (Mitsuba
    /// makes them right after, from the same viewpoint).
    std::tuple<DynamicBuffer<UInt32>, DynamicBuffer<Float>>
    precompute(const ScalarPoint3f &viewpoint) const {
        vecsurf::Vec3 V(viewpoint.x(), viewpoint.y(), viewpoint.z());
        const auto &S = *m_surfaces;
        m_seen = {};
        const int C = S.size() > 1 ? std::max(8, (int) (128 / std::sqrt((double) S.size()))) : 128;
        std::vector<vecsurf::Chord> chords;
        for (size_t k = 0; k < S.size(); ++k) {
            chords.clear();
            vecsurf::contour_chords(S[k], V, C, chords);
            for (const vecsurf::Chord &c : chords) m_seen.push(k, Contour, c.a, c.b, c.length);
        }
        for (size_t i = 0; i < m_pieces.size(); ++i) m_seen.push_from(m_pieces, i);
        if (m_seen.size() == 0)  // nothing to see: one index that samples nothing
            return { dr::full<DynamicBuffer<UInt32>>(NoSegment, 1),
                     dr::full<DynamicBuffer<Float>>(1.f, 1) };
        m_seen.upload();
        return { dr::arange<DynamicBuffer<UInt32>>(m_seen.size()),
                 dr::load<DynamicBuffer<Float>>(m_seen.weight.data(), m_seen.size()) };
    }

    /// A point of precomputed segment `index` (sample_precomputed_silhouette)
    /// and its density per unit length of the silhouette, given the segment.
    SilhouetteSample3f sample_precomputed(const Point3f &viewpoint, const UInt32 &index,
                                          const Float &sample, const Theta &theta,
                                          const Shape *shape, Mask active) const {
        active &= index < (uint32_t) m_seen.size();
        if (m_seen.size() == 0)
            return dr::zeros<SilhouetteSample3f>();
        Segment s = m_seen.gather(index, active);
        ParameterPoint q = s.at(*m_interaction, sample, active);
        Mask on_contour = s.edge == Contour;

        // A piece of an edge: the point stays on it
        WorldJets J = m_interaction->template world_jets<1>(q.u, q.v, q.surface, theta, active);
        auto [ss, speed] = perimeter(q, s, dr::normalize(J.p - viewpoint), theta, shape,
                                     active && !on_contour);

        // A chord: onto the contour across it (along w), at the contour's
        // speed dp/ds = F_u c_u' + F_v c_v', c' = (b - a) + lambda' w, where
        // lambda' = -grad g . (b - a) / grad g . w keeps g at 0 along c
        Vector2f chord = s.b - s.a, w(-chord.y(), chord.x());
        Mask found = to_contour(q, false, w, viewpoint, ChordSteps, theta, active && on_contour);
        Local L = local(q, theta, found);
        Vector2f grad = contour(L, viewpoint).second;
        Vector2f c = chord - dr::dot(grad, chord) / dr::dot(grad, w) * w;
        SilhouetteSample3f ss_c = interior(q, L, dr::normalize(L.J.p - viewpoint), shape, found);

        ss = dr::select(on_contour, ss_c, ss);
        speed = dr::select(on_contour, dr::norm(L.J.fu * c.x() + L.J.fv * c.y()), speed);
        Mask valid = speed > 0.f && dr::isfinite(speed);
        ss.pdf = dr::select(valid, dr::rcp(speed), 0.f);
        ss.discontinuity_type = dr::select(valid, ss.discontinuity_type,
                                           (uint32_t) DiscontinuityFlags::Empty);
        ss.flags = ss.discontinuity_type;
        return finite_or_empty(ss, true);
    }

private:
    /// Newton steps onto the contour: across a chord from a point of it (it
    /// is close), and along the gradient from any point.
    static constexpr int ChordSteps = 4, GradientSteps = 10;
    /// |g| (a cosine) below which a point is on the contour.
    static constexpr float ContourTolerance = 1e-4f;
    /// The segments' kind after the four edges (Surface::Edge): a contour chord.
    static constexpr uint32_t Contour = 4;
    /// Per surface flags after its perimeter edges (bit e for Edge e).
    static constexpr uint32_t WrapU = 1u << 4, WrapV = 1u << 5;
    static constexpr uint32_t NoSegment = 0xffffffffu;

    using UV = vecsurf::UV;

    /// A segment of a parameter rectangle from (u, v) = a to b: a chord of
    /// the contour or a piece of an edge.
    struct Segment {
        UInt32 surface, edge;
        Vector2f a, b;

        /// The point at the fraction x of the segment (inside the ranges).
        ParameterPoint at(const Interaction &I, const Float &x, Mask active) const {
            ParameterPoint q;
            q.surface = surface;
            q.R = I.ranges_of(surface, active);
            Vector2f p = dr::fmadd(b - a, x, a);
            q.u = dr::clip(p.x(), q.R.u_lo, q.R.u_hi);
            q.v = dr::clip(p.y(), q.R.v_lo, q.R.v_hi);
            return q;
        }

        /// Where q falls along the segment (the inverse of at()).
        Float fraction(const ParameterPoint &q) const {
            Vector2f ab = b - a;
            return dr::clip(dr::dot(Vector2f(q.u, q.v) - a, ab) / dr::squared_norm(ab), 0.f, 1.f);
        }
    };

    /// Segments on the host (with their lengths, the sampling weights) and
    /// as the arrays the variant reads.
    struct SegmentTable {
        std::vector<uint32_t> ids;      ///< surface, edge (or Contour) per segment
        std::vector<ScalarFloat> ends;  ///< a.u, a.v, b.u, b.v per segment
        std::vector<ScalarFloat> weight;
        DynamicBuffer<UInt32> ids_buf;
        DynamicBuffer<Float> ends_buf;

        size_t size() const { return weight.size(); }

        void push(size_t surface, uint32_t edge, const UV &a, const UV &b, double length) {
            ids.insert(ids.end(), { (uint32_t) surface, edge });
            ends.insert(ends.end(), { (ScalarFloat) a.u, (ScalarFloat) a.v, (ScalarFloat) b.u,
                                      (ScalarFloat) b.v });
            weight.push_back((ScalarFloat) length);
        }

        void push_from(const SegmentTable &t, size_t i) {
            ids.insert(ids.end(), t.ids.begin() + 2 * i, t.ids.begin() + 2 * i + 2);
            ends.insert(ends.end(), t.ends.begin() + 4 * i, t.ends.begin() + 4 * i + 4);
            weight.push_back(t.weight[i]);
        }

        void upload() {
            ids_buf = dr::load<DynamicBuffer<UInt32>>(ids.data(), ids.size());
            ends_buf = dr::load<DynamicBuffer<Float>>(ends.data(), ends.size());
        }

        Segment gather(const UInt32 &i, Mask active) const {
            Segment s;
            s.surface = dr::gather<UInt32>(ids_buf, 2 * i, active);
            s.edge = dr::gather<UInt32>(ids_buf, 2 * i + 1, active);
            auto end = [&](uint32_t k) { return dr::gather<Float>(ends_buf, 4 * i + k, active); };
            s.a = Vector2f(end(0), end(1));
            s.b = Vector2f(end(2), end(3));
            return s;
        }
    };

    // -----------------------------------------------------------------
    //  Boundary segments on the variant's types
    // -----------------------------------------------------------------

    /** An empty sample where a sample has no finite boundary term, or (with
        `density`) no positive density: at a pole, where F_u x F_v vanishes
        and the point is sampled with density 0, or where no silhouette was
        found. The integrators skip an empty sample; a NaN they would
        multiply into the gradient. */
    static SilhouetteSample3f finite_or_empty(const SilhouetteSample3f &ss, bool density) {
        auto finite3 = [](const auto &x) {
            return dr::isfinite(x.x()) && dr::isfinite(x.y()) && dr::isfinite(x.z());
        };
        Mask ok = ss.discontinuity_type != (uint32_t) DiscontinuityFlags::Empty &&
                  dr::isfinite(ss.foreshortening) && finite3(ss.p) && finite3(ss.n) &&
                  finite3(ss.d) && finite3(ss.silhouette_d);
        if (density)
            ok &= ss.pdf > 0.f && dr::isfinite(ss.pdf);
        SilhouetteSample3f out = dr::select(ok, ss, dr::zeros<SilhouetteSample3f>());
        out.flags = ss.flags;
        return out;
    }

    /// Second-order jets at q and the unit normal (the limit normal at a pole).
    struct Local {
        WorldJets J;
        Normal3f n;
    };

    Local local(const ParameterPoint &q, const Theta &theta, Mask active) const {
        Local L;
        L.J = m_interaction->template world_jets<2>(q.u, q.v, q.surface, theta, active);
        L.n = dr::normalize(
            m_interaction->normal_direction(q.u, q.v, q.surface, q.R, L.J, theta, active));
        return L;
    }

    UInt32 surface_flags(const UInt32 &surface, Mask active) const {
        return dr::gather<UInt32>(m_flags, surface, active);
    }

    /// G^-1 x for the first fundamental form G: a gradient in (u, v) raised
    /// to the direction of steepest ascent on the surface.
    static Vector2f metric_gradient(const WorldJets &J, const Vector2f &x) {
        Float A = dr::squared_norm(J.fu), B = dr::dot(J.fu, J.fv), C = dr::squared_norm(J.fv);
        Float inv_det = dr::rcp(A * C - B * B);
        return { (C * x.x() - B * x.y()) * inv_det, (A * x.y() - B * x.x()) * inv_det };
    }

    /// (a, b) with a F_u + b F_v = x, for x in the tangent plane (the
    /// chart's normal equations; the normal part of x drops out).
    static Vector2f tangent_coordinates(const WorldJets &J, const Vector3f &x) {
        return metric_gradient(J, Vector2f(dr::dot(J.fu, x), dr::dot(J.fv, x)));
    }

    /// The second fundamental form (n . F_uu, n . F_uv, n . F_vv).
    static Vector3f second_form(const Local &L) {
        return { dr::dot(L.n, L.J.fuu), dr::dot(L.n, L.J.fuv), dr::dot(L.n, L.J.fvv) };
    }

    /** g = n . e / |e| with e = F - V, and its gradient in (u, v). With the
        tangent part of e = alpha F_u + beta F_v, Weingarten's n_u . e =
        -(alpha h_uu + beta h_uv) and n_v . e = -(alpha h_uv + beta h_vv):
        near a pole n_u = (N_u - n (n . N_u)) / |N| would cancel to noise. */
    static std::pair<Float, Vector2f> contour(const Local &L, const Point3f &viewpoint) {
        Vector3f e = L.J.p - viewpoint;
        Float inv_e = dr::rsqrt(dr::squared_norm(e)), g = dr::dot(L.n, e) * inv_e;
        Vector2f t = tangent_coordinates(L.J, e);
        Vector3f h = second_form(L);
        Float gu = -(t.x() * h.x() + t.y() * h.y()) * inv_e - g * dr::dot(e, L.J.fu) * inv_e * inv_e,
              gv = -(t.x() * h.y() + t.y() * h.z()) * inv_e - g * dr::dot(e, L.J.fv) * inv_e * inv_e;
        return { g, Vector2f(gu, gv) };
    }

    /// Newton's method on g from q, along w or along the gradient on the
    /// surface (towards the centre of the ranges where g has no slope: the
    /// contour lies every way from a pole that faces the viewpoint). A parameter that does not
    /// wrap is held inside its range, one that wraps is carried back into it.
    /// True where it ends on the contour.
    Mask to_contour(ParameterPoint &q, bool along_gradient, const Vector2f &w,
                    const Point3f &viewpoint, int steps, const Theta &theta, Mask active) const {
        UInt32 flags = surface_flags(q.surface, active);
        Mask wrap_u = (flags & WrapU) != 0u, wrap_v = (flags & WrapV) != 0u;
        Vector2f range(q.R.su, q.R.sv), start(q.u, q.v),
                 centre(dr::fmadd(q.R.su, 0.5f, q.R.u_min), dr::fmadd(q.R.sv, 0.5f, q.R.v_min));
        // A step goes at most a quarter of the chord (of the ranges)
        Float limit = along_gradient ? Float(0.25f) : 0.25f * dr::norm(w), g = 0.f;
        for (int k = 0;; ++k) {
            Local L = local(q, theta, active);
            auto [gk, grad] = contour(L, viewpoint);
            g = gk;
            if (k == steps) break;
            Mask flat = along_gradient && !(dr::norm(grad * range) > 1e-3f);
            // The gradient on the surface (raised by the metric), not in the
            // parameters: on a sphere it runs along the great circle through
            // the viewpoint's axis, to the nearest contour point as Mitsuba's
            // sphere projects; where the metric degenerates (a pole), grad
            Vector2f up = metric_gradient(L.J, grad);
            up = dr::select(dr::isfinite(up.x()) && dr::isfinite(up.y()), up, grad);
            Vector2f dir = along_gradient ? dr::select(flat, centre - Vector2f(q.u, q.v), up) : w;
            Float reach = limit / (along_gradient ? dr::norm(dir / range) : dr::norm(dir));
            Float t = -g / dr::dot(grad, dir);  // +-inf or NaN without slope: the reach
            t = dr::select(dr::abs(t) < reach, t, dr::copysign(reach, t));
            t = dr::select(flat, reach, dr::select(g == 0.f, 0.f, t));
            q.u = dr::fmadd(dir.x(), t, q.u);
            q.v = dr::fmadd(dir.y(), t, q.v);
            q.u = dr::select(wrap_u, q.u, dr::clip(q.u, q.R.u_lo, q.R.u_hi));
            q.v = dr::select(wrap_v, q.v, dr::clip(q.v, q.R.v_lo, q.R.v_hi));
        }
        // Where it went astray (N vanishing at a pole), back to the start
        Mask finite = dr::isfinite(q.u) && dr::isfinite(q.v) && dr::isfinite(g);
        q.u = dr::select(finite, q.u, start.x());
        q.v = dr::select(finite, q.v, start.y());
        q.u = dr::clip(dr::select(wrap_u, wrap(q.u, q.R.u_min, q.R.su), q.u), q.R.u_lo, q.R.u_hi);
        q.v = dr::clip(dr::select(wrap_v, wrap(q.v, q.R.v_min, q.R.sv), q.v), q.R.v_lo, q.R.v_hi);
        return active && finite && dr::abs(g) < ContourTolerance;
    }

    static Float wrap(const Float &x, const Float &lo, const Float &period) {
        Float t = (x - lo) / period;
        return lo + (t - dr::floor(t)) * period;
    }

    /// An interior boundary segment at q along the tangent direction d.
    SilhouetteSample3f interior(const ParameterPoint &q, const Local &L, const Vector3f &d,
                                const Shape *shape, Mask active) const {
        const WorldJets &J = L.J;
        // d = a F_u + b F_v; the normal curvature along d, and the conjugate
        // direction t: h(d, t) = 0
        Vector2f c = tangent_coordinates(J, d);
        Float a = c.x(), b = c.y();
        Vector3f h = second_form(L);
        Float kappa = (a * a * h.x() + 2.f * a * b * h.y() + b * b * h.z()) /
                      dr::squared_norm(J.fu * a + J.fv * b);
        Vector3f t = J.fu * (a * h.y() + b * h.z()) - J.fv * (a * h.x() + b * h.y());

        SilhouetteSample3f ss = dr::zeros<SilhouetteSample3f>();
        ss.p = J.p;
        ss.d = d;
        ss.n = dr::select(kappa > 0.f, -L.n, L.n);
        // A flat direction (a plane, an asymptotic line) has no conjugate: across d
        ss.silhouette_d = dr::select(dr::squared_norm(t) > 0.f, dr::normalize(t),
                                     dr::cross(L.n, d));
        ss.foreshortening = dr::abs(kappa);
        ss.uv = m_interaction->to_uv(q.u, q.v, q.surface, q.R);
        ss.prim_index = UVPrimIndex;
        ss.discontinuity_type = dr::select(active, (uint32_t) DiscontinuityFlags::InteriorType,
                                           (uint32_t) DiscontinuityFlags::Empty);
        ss.shape = shape;
        return ss;
    }

    /// A perimeter boundary segment at q, on the edge of s, along d; and
    /// |dp/dx| for the fraction x along s.
    std::pair<SilhouetteSample3f, Float> perimeter(const ParameterPoint &q, const Segment &s,
                                                   const Vector3f &d, const Theta &theta,
                                                   const Shape *shape, Mask active) const {
        WorldJets J = m_interaction->template world_jets<1>(q.u, q.v, q.surface, theta, active);
        Mask u_edge = s.edge < 2u;  // u fixed, v runs along it
        Vector3f tangent = dr::select(u_edge, J.fv, J.fu);
        // Into the surface: +F_u at u_min, -F_u at u_max, +F_v at v_min, -F_v at v_max
        Vector3f inward = dr::select(u_edge, J.fu, J.fv) *
                          dr::select((s.edge & 1u) == 0u, Float(1.f), Float(-1.f));
        Vector2f ab = s.b - s.a;

        SilhouetteSample3f ss = dr::zeros<SilhouetteSample3f>();
        ss.p = J.p;
        ss.d = d;
        ss.silhouette_d = dr::normalize(tangent);
        Vector3f n = dr::cross(d, ss.silhouette_d);
        ss.foreshortening = dr::norm(n);
        n = dr::normalize(n);
        ss.n = dr::select(dr::dot(n, inward) > 0.f, -n, n);
        ss.uv = m_interaction->to_uv(q.u, q.v, q.surface, q.R);
        ss.prim_index = UVPrimIndex;
        ss.discontinuity_type = dr::select(active, (uint32_t) DiscontinuityFlags::PerimeterType,
                                           (uint32_t) DiscontinuityFlags::Empty);
        ss.shape = shape;
        return { ss, dr::norm(tangent) * dr::abs(dr::select(u_edge, ab.y(), ab.x())) };
    }

    /// The perimeter edge of q's surface nearest to q in the parameters
    /// (relative to the ranges), as a segment; false where it has none.
    std::pair<Segment, Mask> nearest_edge(const ParameterPoint &q, Mask active) const {
        UInt32 flags = surface_flags(q.surface, active);
        Float x = (q.u - q.R.u_min) / q.R.su, y = (q.v - q.R.v_min) / q.R.sv;
        Float distance[4] = { x, 1.f - x, y, 1.f - y }, best = dr::Infinity<Float>;
        UInt32 edge = 0u;
        for (uint32_t e = 0; e < 4; ++e) {
            Mask nearer = ((flags >> e) & 1u) != 0u && distance[e] < best;
            best = dr::select(nearer, distance[e], best);
            edge = dr::select(nearer, e, edge);
        }
        Float u0 = q.R.u_min, u1 = q.R.u_min + q.R.su, v0 = q.R.v_min, v1 = q.R.v_min + q.R.sv;
        Segment s;
        s.surface = q.surface;
        s.edge = edge;
        Float eu = dr::select(edge == 1u, u1, u0), ev = dr::select(edge == 3u, v1, v0);
        Mask u_edge = edge < 2u;
        s.a = Vector2f(dr::select(u_edge, eu, u0), dr::select(u_edge, v0, ev));
        s.b = Vector2f(dr::select(u_edge, eu, u1), dr::select(u_edge, v1, ev));
        return { s, active && best < dr::Infinity<Float> };
    }

    bool m_trimmed = false;
    const std::vector<vecsurf::Surface> *m_surfaces = nullptr;
    const Interaction *m_interaction = nullptr;
    const AreaSampler<Float, Spectrum> *m_area = nullptr;
    SegmentTable m_pieces;          ///< the perimeter edges in pieces
    mutable SegmentTable m_seen;    ///< the last precompute's chords and pieces
    DynamicBuffer<UInt32> m_flags;  ///< per surface: perimeter edges (bit e), WrapU, WrapV
    DiscreteDistribution<Float> m_piece_distr;  ///< pieces by length
};

NAMESPACE_END(mitsuba)
