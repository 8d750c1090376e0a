#include <mitsuba/core/fwd.h>
#include <mitsuba/core/properties.h>
#include <mitsuba/core/transform.h>
#include <mitsuba/core/distr_1d.h>
#include <mitsuba/core/util.h>
#include <mitsuba/render/fwd.h>
#include <mitsuba/render/interaction.h>
#include <mitsuba/render/shape.h>

#include "area_sampling.h"
#include "domain_iteration.h"
#include "surface_properties.h"

NAMESPACE_BEGIN(mitsuba)

/**!

.. _shape-vectorsurface:

Vector-defined surface (:monosp:`vectorsurface`)
------------------------------------------------

A surface given in vector (parametric) form F(u, v) = (x(u, v), y(u, v), z(u, v)),
rendered exactly: rays are intersected with the formula itself, not with a
tessellation. The method is Gusyatin and Semikin (2008): the surface is sampled
with a step set by the angular error ``gamma`` and the viewing distance
``min_distance``, the samples are sorted into an octree of box domains, a domain is
split until the surface has at most one extremum along each axis inside it, face
neighbours are added so that no domain is missed, and inside each domain a Newton
iteration solves o + t d = F(u, v).

.. pluginparameters::

 * - x, y, z
   - |string|
   - The coordinates of F as expressions in ``u`` and ``v``: numbers, ``pi``, ``e``,
     the shape's other ``float`` properties by name, ``+ - * / ^`` (power, right
     associative), unary minus, parentheses, and the functions ``sin cos tan asin
     acos atan atan2(y, x) sinh cosh tanh exp log sqrt abs pow(a, b) min(a, b)
     max(a, b)``. (Required)

 * - u_min, u_max, v_min, v_max
   - |float| or |string|
   - The parameter ranges; a string holds a constant expression such as ``2*pi``.
     (Default: 0 and 1 for both parameters)

 * - (any other name)
   - |float|
   - A named constant usable in x, y, z and in the ranges (for example ``R``, ``r``).

 * - gamma
   - |float|
   - Angular error of the visualization system in radians: the surface may move by
     at most ``gamma * min_distance`` between two neighbouring samples, eq. (3).
     (Default: 2^-10 = 0.000977)

 * - min_distance
   - |float|
   - L_min, the smallest distance from which the surface will be viewed, in world
     units. Sets the sampling step dp = L_min gamma / max(|F_u| + |F_v|).
     Hits are exact whatever its value: it only sets how finely the domains are
     classified. (Default: the diagonal of the surface's bounding box, raised
     where needed so that the sampling takes at most 2^21 = 2 097 152 samples)

 * - accuracy_source
   - |string|
   - Set by the package's loaders (``vecsurf.load_file``, ``vecsurf.load_dict``) when
     they derive ``gamma`` and/or ``min_distance`` from the scene's sensors: says where
     the values came from, in ``str(shape)``. A derived ``min_distance`` is raised,
     like the default, where the sampling would need more than 2^21 samples.
     (Default: empty, the values are the user's or the defaults above)

 * - max_depth
   - |int|
   - Deepest level of the octree, 1 to 20. Domains around singular points (a pole,
     a cone's apex) may never meet the split criterion; they stop here, and
     ``str(shape)`` reports how many did. (Default: 10)

 * - neighbors
   - |bool|
   - Stage 3 of the method: add the face neighbours of every domain that holds the
     surface. (Default: |true|)

 * - split
   - |string|
   - Split criterion. ``extrema``: the paper's, split while p_x OR p_y OR p_z.
     ``extrema+normals``: the paper's, or while the normals inside the domain spread
     beyond a cone of half-angle ``max_normal_angle``. (Default: ``extrema+normals``)

 * - max_normal_angle
   - |float|
   - Half-angle in radians of the normal cone for ``split="extrema+normals"``.
     (Default: 0.25)

 * - max_samples
   - |int|
   - Refuse a sampling step that needs more samples than this. (Default: 16777216)

 * - flip_normals
   - |bool|
   - Flip the normal F_u x F_v. (Default: |false|)

 * - compute_all
   - |bool|
   - For benchmarks: fill every field of the interaction (``dp_du``, ``dp_dv``,
     ``dn_du``, ``dn_dv`` from second derivatives) whatever the ray flags ask for.
     Normally only what they ask for is computed. (Default: |false|)

 * - to_world
   - |transform|
   - Object to world transformation: any affine map, non-uniform scales and shears
     included. The tree is built in world space. (Default: none)
   - |exposed|

As an area light (``<emitter type="area"/>`` inside the shape) it works with every
integrator: positions are sampled by area from a table of 64 x 64 parameter cells
weighted by their areas (the cells ``surface_area()`` integrates), uniform in (u, v)
inside a cell; ``pdf_position`` reads ``uv``, which every interaction fills; a
textured radiance samples through ``eval_parameterization``. Only a shape with an
emitter builds the table; ``str(shape)`` says whether it has one.

The hit carries (u, v) in ``prim_uv``; ``uv`` is (u, v) mapped to [0, 1]^2, ``n`` is
F_u x F_v normalized, ``dp_du``/``dp_dv`` are the derivatives with respect to that
``uv`` (``dp_du``/``dp_dv`` only when the ray flags ask for them or for a shading
frame), and ``dn_du``/``dn_dv`` come from exact second derivatives when the ray
flags ask for them. Each leaf domain that holds the surface is one primitive of the
scene's Embree BVH. In the ``llvm_*`` variants a direct call of
``shape.ray_intersect_preliminary(ray)`` walks the whole classification tree and
returns the scene's hit; in the ``scalar_*`` variants it tests domain ``prim_index``
only, as Embree does. The ``cuda_*`` variants cannot trace it (see below).

.. tabs::
    .. code-tab:: xml

        <shape type="vectorsurface">
            <string name="x" value="(R + r*cos(v)) * cos(u)"/>
            <string name="y" value="(R + r*cos(v)) * sin(u)"/>
            <string name="z" value="r*sin(v)"/>
            <float name="u_min" value="0"/> <string name="u_max" value="2*pi"/>
            <float name="v_min" value="0"/> <string name="v_max" value="2*pi"/>
            <float name="R" value="1"/> <float name="r" value="0.35"/>
            <bsdf type="roughconductor"/>
        </shape>
 */

template <typename Float_> struct JitMath {
    using T = Float_;
    static T sin(const T &x) { return dr::sin(x); }
    static T cos(const T &x) { return dr::cos(x); }
    static void sincos(const T &x, T &s, T &c) { std::tie(s, c) = dr::sincos(x); }
    static T tan(const T &x) { return dr::tan(x); }
    static T asin(const T &x) { return dr::asin(x); }
    static T acos(const T &x) { return dr::acos(x); }
    static T atan(const T &x) { return dr::atan(x); }
    static T atan2(const T &y, const T &x) { return dr::atan2(y, x); }
    static T sinh(const T &x) { return dr::sinh(x); }
    static T cosh(const T &x) { return dr::cosh(x); }
    static T tanh(const T &x) { return dr::tanh(x); }
    static T exp(const T &x) { return dr::exp(x); }
    static T log(const T &x) { return dr::log(x); }
    static T sqrt(const T &x) { return dr::sqrt(x); }
    static T abs(const T &x) { return dr::abs(x); }
    static T sign(const T &x) { return dr::select(x < 0.f, T(-1.f), T(1.f)); }
    static T select_lt(const T &a, const T &b, const T &x, const T &y) {
        return dr::select(a < b, x, y);
    }
};

template <typename Float, typename Spectrum>
class VectorSurface final : public Shape<Float, Spectrum> {
public:
    MI_IMPORT_BASE(Shape, m_to_world, m_is_instance, m_shape_type, initialize, mark_dirty,
                   get_children_string)
    MI_IMPORT_TYPES()

    using typename Base::ScalarSize;
    using typename Base::ScalarIndex;

    /// Samples the default min_distance may use (see the parameter table).
    static constexpr uint64_t DefaultSampleBudget = 1ull << 21;

    VectorSurface(const Properties &props) : Base(props) {
        if constexpr (dr::is_cuda_v<Float>)
            Throw("vectorsurface: the cuda_* variants cannot trace this shape: Mitsuba 3.9.1 "
                  "has OptiX intersection programs only for its built-in shapes, none for a "
                  "shape built outside Mitsuba. Use a CPU variant: llvm_ad_rgb, llvm_ad_mono, "
                  "llvm_ad_spectral (and _polarized), or scalar_rgb, scalar_spectral, "
                  "scalar_spectral_polarized.");

        m_flip_normals = props.get<bool>("flip_normals", false);
        m_compute_all = props.get<bool>("compute_all", false);
        m_surface = read_surface(props, "vectorsurface", m_expr);
        read_tree_parameters(props);
        m_explicit_min_distance = props.has_property("min_distance");
        if (m_explicit_min_distance)
            m_params.min_distance = props.get<ScalarFloat>("min_distance");
        if (m_explicit_min_distance &&
            !(m_params.min_distance > 0 && std::isfinite(m_params.min_distance)))
            Throw("vectorsurface: 'min_distance' must be a finite number > 0 (it is %f): "
                  "the smallest distance from which the surface is viewed, in world units",
                  m_params.min_distance);
        build();
        initialize();
    }

    // =============================================================
    //! @{ \name Construction: the surface language and the tree
    // =============================================================

    void read_tree_parameters(const Properties &props) {
        m_params.gamma = props.get<ScalarFloat>("gamma", (ScalarFloat) std::ldexp(1.0, -10));
        if (!(m_params.gamma > 0 && m_params.gamma < 1))
            Throw("vectorsurface: 'gamma' must lie in (0, 1) radians (it is %f): the "
                  "angular error of the visualization system, e.g. 0.000977 (2^-10)",
                  m_params.gamma);
        m_params.max_depth = (int) props.get<int64_t>("max_depth", 10);
        if (m_params.max_depth < 1 || m_params.max_depth > 20)
            Throw("vectorsurface: 'max_depth' must lie in [1, 20] (it is %d)",
                  m_params.max_depth);
        m_params.neighbors = props.get<bool>("neighbors", true);
        std::string split = props.get<std::string>("split", "extrema+normals");
        if (split == "extrema")
            m_params.split = vecsurf::SplitCriterion::Extrema;
        else if (split == "extrema+normals")
            m_params.split = vecsurf::SplitCriterion::ExtremaNormals;
        else
            Throw("vectorsurface: 'split' must be \"extrema\" or \"extrema+normals\" "
                  "(it is \"%s\")", split);
        m_params.max_normal_angle = props.get<ScalarFloat>("max_normal_angle", 0.25f);
        if (!(m_params.max_normal_angle > 0 && m_params.max_normal_angle < dr::Pi<double>))
            Throw("vectorsurface: 'max_normal_angle' must lie in (0, pi) radians (it is %f)",
                  m_params.max_normal_angle);
        int64_t max_samples = props.get<int64_t>("max_samples", 1ll << 24);
        if (max_samples < 9)
            Throw("vectorsurface: 'max_samples' must be at least 9 (it is %d)", max_samples);
        m_params.max_samples = (uint64_t) max_samples;
        m_accuracy_source = props.get<std::string>("accuracy_source", "");
    }

    /// Build the classification tree for the current to_world.
    void build() {
        set_to_world(m_surface, m_to_world.scalar());

        vecsurf::TreeParameters params = m_params;
        try {
            m_surface.detect_wrap();
            if (!m_explicit_min_distance) {
                params.min_distance = bbox_diagonal_estimate();
                params.default_sample_budget = DefaultSampleBudget;
            } else if (!m_accuracy_source.empty()) {
                params.default_sample_budget = DefaultSampleBudget;  // derived, not asked for
            }
            m_tree = vecsurf::TreeBuilder(m_surface, params).build();
        } catch (const vecsurf::TreeError &e) {
            Throw("vectorsurface: %s", e.what());
        }
        m_min_distance_used = m_tree.stats.min_distance;
        m_iteration = std::make_unique<vecsurf::DomainIteration>(m_surface, m_tree);
        m_area_cells = vecsurf::integrate_cell_areas(m_surface);
        m_surface_area = m_area_cells.total;
        if (this->is_emitter())
            build_area_sampling();
        m_has_singular = find_singular();
        // The parameter ranges as floats that lie inside them
        auto inside = [](double lo, double hi, ScalarFloat &flo, ScalarFloat &fhi) {
            flo = (ScalarFloat) lo;
            fhi = (ScalarFloat) hi;
            if ((double) flo < lo) flo = std::nextafter(flo, fhi);
            if ((double) fhi > hi) fhi = std::nextafter(fhi, flo);
        };
        inside(m_surface.u_min, m_surface.u_max, m_u_lo, m_u_hi);
        inside(m_surface.v_min, m_surface.v_max, m_v_lo, m_v_hi);
    }

    double bbox_diagonal_estimate() const {
        vecsurf::Vec3 lo, hi;
        if (!m_surface.grid_bounds(65, lo, hi))
            throw vecsurf::TreeError(
                "the surface is not finite everywhere on its parameter ranges: an "
                "expression is undefined there (sqrt or log of a negative value, "
                "division by zero, ...). Restrict u_min/u_max/v_min/v_max");
        double d = vecsurf::norm(hi - lo);
        if (!(d > 0) || !std::isfinite(d))
            throw vecsurf::TreeError("the bounding box of the surface is degenerate or infinite");
        return d;
    }

    /// Does F_u x F_v vanish somewhere (poles, apices, degenerate edges)?
    bool find_singular() const {
        const int G = 129;
        for (int i = 0; i < G; ++i)
            for (int j = 0; j < G; ++j) {
                vecsurf::SurfacePoint s = m_surface.eval(
                    m_surface.u_min + (m_surface.u_max - m_surface.u_min) * i / (G - 1),
                    m_surface.v_min + (m_surface.v_max - m_surface.v_min) * j / (G - 1));
                if (vecsurf::is_singular(s.fu, s.fv)) return true;
            }
        return false;
    }

    void traverse(TraversalCallback *cb) override {
        Base::traverse(cb);
        cb->put("to_world", m_to_world, ParamFlags::NonDifferentiable);
    }

    void parameters_changed(const std::vector<std::string> &keys) override {
        if (keys.empty() || string::contains(keys, "to_world")) {
            if constexpr (dr::is_llvm_v<Float>)
                dr::sync_thread();  // running kernels may still read the tree
            m_to_world = m_to_world.value().update();
            build();
            mark_dirty();
        }
        Base::parameters_changed(keys);
    }

    //! @}
    // =============================================================

    // =============================================================
    //! @{ \name Bounding boxes and area
    // =============================================================

    static ScalarBoundingBox3f to_bbox(const vecsurf::Box &b) {
        ScalarBoundingBox3f r;
        for (int a = 0; a < 3; ++a) {
            // Round outwards: Embree must never cull a box the surface touches
            r.min[a] = std::nextafter((float) b.lo[a], -std::numeric_limits<float>::infinity());
            r.max[a] = std::nextafter((float) b.hi[a], std::numeric_limits<float>::infinity());
        }
        return r;
    }

    ScalarBoundingBox3f bbox() const override { return to_bbox(m_tree.root); }

    /// The domain's box, shrunk to the bounds of the pieces it holds: a root
    /// is accepted only inside both, so Embree may cull the rest.
    ScalarBoundingBox3f bbox(ScalarIndex index) const override {
        return to_bbox(m_tree.primitive_bounds(index));
    }

    ScalarSize primitive_count() const override { return (ScalarSize) m_tree.domains.size(); }

    Float surface_area() const override { return Float((ScalarFloat) m_surface_area); }

    bool has_flipped_normals() const override { return m_flip_normals; }

    //! @}
    // =============================================================

    // =============================================================
    //! @{ \name Sampling positions (area emitters)
    // =============================================================

    /// The table of parameter cells by area; only a shape with an emitter builds it.
    void build_area_sampling() {
        std::vector<ScalarFloat> pmf(m_area_cells.area.begin(), m_area_cells.area.end());
        m_area_distr = DiscreteDistribution<Float>(pmf.data(), pmf.size());
    }

    /// The normalized probability of the parameter cell that holds (u, v).
    Float cell_probability(const Float &u, const Float &v, Mask active) const {
        const int C = vecsurf::AreaCells::Cells;
        auto index = [&](const Float &x, double lo, double size) {
            return UInt32(dr::clip(dr::floor2int<Int32>((x - (ScalarFloat) lo) *
                                                        (ScalarFloat) (1.0 / size)),
                                   0, C - 1));
        };
        UInt32 cell = index(u, m_surface.u_min, m_area_cells.du) * (uint32_t) C +
                      index(v, m_surface.v_min, m_area_cells.dv);
        return m_area_distr.eval_pmf_normalized(cell, active);
    }

    /// Density by area at F(u, v): the cell's probability spread uniformly over
    /// its (u, v) rectangle, divided by the area element |F_u x F_v|.
    Float area_density(const Float &cell_pmf, const Vector3f &fu, const Vector3f &fv) const {
        Float jacobian = dr::norm(dr::cross(fu, fv)) *
                         (ScalarFloat) (m_area_cells.du * m_area_cells.dv);
        // At a pole the element vanishes: no finite density, and no sample lands there
        return dr::select(jacobian > 0.f, cell_pmf / jacobian, 0.f);
    }

    void require_area_sampling() const {
        if (m_area_distr.empty())
            Throw("vectorsurface: positions are sampled only on a shape that carries an "
                  "emitter (<emitter type=\"area\"/> inside the shape)");
    }

    PositionSample3f sample_position(Float time, const Point2f &sample,
                                     Mask active) const override {
        MI_MASK_ARGUMENT(active);
        require_area_sampling();
        const uint32_t C = vecsurf::AreaCells::Cells;
        auto [cell, sx, cell_pmf] = m_area_distr.sample_reuse_pmf(sample.x(), active);
        UInt32 i = cell / C, j = cell - i * C;
        Float u = dr::clip((ScalarFloat) m_surface.u_min +
                               (Float(i) + dr::clip(sx, 0.f, 1.f)) * (ScalarFloat) m_area_cells.du,
                           m_u_lo, m_u_hi),
              v = dr::clip((ScalarFloat) m_surface.v_min +
                               (Float(j) + sample.y()) * (ScalarFloat) m_area_cells.dv,
                           m_v_lo, m_v_hi);
        WorldJets J = world_jets<1>(u, v);
        Vector3f N = normal_direction(u, v, J);

        PositionSample3f ps = dr::zeros<PositionSample3f>();
        ps.p = J.p;
        ps.n = Normal3f(N * dr::rcp(dr::norm(N)));
        if (m_flip_normals)
            ps.n = -ps.n;
        ps.uv = to_uv(u, v);
        ps.time = time;
        ps.pdf = area_density(cell_pmf, J.fu, J.fv);
        ps.delta = false;
        return ps;
    }

    /// Reads ps.uv, which the interaction always fills.
    Float pdf_position(const PositionSample3f &ps, Mask active) const override {
        MI_MASK_ARGUMENT(active);
        require_area_sampling();
        auto [u, v] = from_uv(ps.uv);
        Float cell_pmf = cell_probability(u, v, active);
        WorldJets J = world_jets<1>(u, v);
        return dr::select(active, area_density(cell_pmf, J.fu, J.fv), 0.f);
    }

    /// The interaction at uv in [0, 1]^2 (textured area lights sample through it).
    SurfaceInteraction3f eval_parameterization(const Point2f &uv, uint32_t ray_flags,
                                               Mask active) const override {
        MI_MASK_ARGUMENT(active);
        PreliminaryIntersection3f pi = dr::zeros<PreliminaryIntersection3f>();
        pi.t = 0.f;
        auto [u, v] = from_uv(uv);
        pi.prim_uv = Point2f(u, v);
        pi.shape = this;
        active &= dr::all((uv >= 0.f) && (uv <= 1.f));
        SurfaceInteraction3f si =
            compute_surface_interaction(dr::zeros<Ray3f>(), pi, ray_flags, 0, active);
        Ray3f ray(si.p + si.n, -si.n, 0.f, Wavelength(0.f));
        si.finalize_surface_interaction(pi, ray, ray_flags, active);
        return si;
    }

    //! @}
    // =============================================================

    // =============================================================
    //! @{ \name Ray tracing routines
    // =============================================================

    template <typename FloatP, typename Ray3fP>
    std::tuple<dr::mask_t<FloatP>, FloatP, Point<FloatP, 2>, dr::uint32_array_t<FloatP>,
               dr::uint32_array_t<FloatP>>
    ray_intersect_preliminary_impl(const Ray3fP &ray, ScalarIndex prim_index,
                                   dr::mask_t<FloatP> active, bool any_hit = false) const {
        using MaskP = dr::mask_t<FloatP>;
        using UInt32P = dr::uint32_array_t<FloatP>;
        using Point2fP = Point<FloatP, 2>;

        if constexpr (dr::is_jit_v<FloatP>) {
            // A direct call (Embree never calls the JIT version): walk the tree
            return intersect_tree_jit<FloatP>(ray, active);
        } else if constexpr (dr::is_array_v<FloatP>) {
            // An Embree packet: the same scalar iteration, lane by lane
            FloatP t = dr::Infinity<FloatP>;
            Point2fP uv = dr::zeros<Point2fP>();
            MaskP hit = false;
#if defined(VECSURF_COUNTERS)
            ++vecsurf::counters.packets;
#endif
            for (size_t i = 0; i < dr::size_v<FloatP>; ++i) {
                if (!active.entry(i)) continue;
#if defined(VECSURF_COUNTERS)
                ++vecsurf::counters.lanes;
#endif
                vecsurf::RayD r = to_double(ray, i);
                vecsurf::Hit h = m_iteration->intersect_domain(r, (uint32_t) prim_index, any_hit);
                if (!h.valid()) continue;
                t.entry(i) = (dr::scalar_t<FloatP>) h.t;
                uv.x().entry(i) = (dr::scalar_t<FloatP>) h.u;
                uv.y().entry(i) = (dr::scalar_t<FloatP>) h.v;
                hit.entry(i) = true;
            }
            return { hit, t, uv, UInt32P((uint32_t) -1), UInt32P((uint32_t) prim_index) };
        } else {
            if (!active)
                return { false, dr::Infinity<FloatP>, Point2fP(0.f), (uint32_t) -1, 0 };
            vecsurf::Hit h = m_iteration->intersect_domain(to_double(ray), (uint32_t) prim_index, any_hit);
            if (!h.valid())
                return { false, dr::Infinity<FloatP>, Point2fP(0.f), (uint32_t) -1, 0 };
            return { true, (FloatP) h.t, Point2fP((FloatP) h.u, (FloatP) h.v),
                     (uint32_t) -1, (uint32_t) prim_index };
        }
    }

    template <typename FloatP, typename Ray3fP>
    dr::mask_t<FloatP> ray_test_impl(const Ray3fP &ray, ScalarIndex prim_index,
                                     dr::mask_t<FloatP> active) const {
        return std::get<0>(ray_intersect_preliminary_impl<FloatP>(ray, prim_index, active, true));
    }

    MI_SHAPE_DEFINE_RAY_INTERSECT_METHODS()

    SurfaceInteraction3f compute_surface_interaction(const Ray3f &ray,
                                                     const PreliminaryIntersection3f &pi,
                                                     uint32_t ray_flags,
                                                     uint32_t recursion_depth,
                                                     Mask active) const override {
        MI_MASK_ARGUMENT(active);
        (void) ray;
        if (!m_is_instance && recursion_depth > 0)
            return dr::zeros<SurfaceInteraction3f>();

        // Only what the flags ask for (uv always: pdf_position reads it);
        // compute_all is for benchmarks that measure what this saves
        bool need_dn = m_compute_all || has_flag(ray_flags, RayFlags::dNSdUV) ||
                       has_flag(ray_flags, RayFlags::dNGdUV);
        bool need_dp = need_dn || has_flag(ray_flags, RayFlags::dPdUV) ||
                       has_flag(ray_flags, RayFlags::ShadingFrame);  // built from dp_du

        // prim_uv travels in single precision: rounding may carry it past the
        // end of a range (float(pi) > pi), where F_u x F_v can turn around
        Float u = dr::clip(pi.prim_uv.x(), m_u_lo, m_u_hi),
              v = dr::clip(pi.prim_uv.y(), m_v_lo, m_v_hi);
        WorldJets J = need_dn ? world_jets<2>(u, v) : world_jets<1>(u, v);

        Vector3f N = normal_direction(u, v, J);
        Float inv_len = dr::rcp(dr::norm(N));
        Normal3f n(N * inv_len);
        if (m_flip_normals)
            n = -n;

        ScalarFloat su = (ScalarFloat) (m_surface.u_max - m_surface.u_min),
                    sv = (ScalarFloat) (m_surface.v_max - m_surface.v_min);

        SurfaceInteraction3f si = dr::zeros<SurfaceInteraction3f>();
        si.t = dr::select(active, pi.t, dr::Infinity<Float>);
        si.p = J.p;
        si.n = n;
        si.sh_frame.n = n;
        si.uv = to_uv(u, v);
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
            ScalarFloat s = m_flip_normals ? -1.f : 1.f;
            si.dn_du = dn_du * s;
            si.dn_dv = dn_dv * s;
        }
        si.prim_index = pi.prim_index;
        si.shape = this;
        si.instance = nullptr;
        return si;
    }

    //! @}
    // =============================================================

    std::string to_string() const override {
        const auto &s = m_tree.stats;
        std::ostringstream oss;
        oss << "VectorSurface[" << std::endl
            << "  x = \"" << m_expr[0] << "\"," << std::endl
            << "  y = \"" << m_expr[1] << "\"," << std::endl
            << "  z = \"" << m_expr[2] << "\"," << std::endl
            << "  u = [" << m_surface.u_min << ", " << m_surface.u_max << "]"
            << (m_surface.wrap_u ? " (wraps)" : "") << "," << std::endl
            << "  v = [" << m_surface.v_min << ", " << m_surface.v_max << "]"
            << (m_surface.wrap_v ? " (wraps)" : "") << "," << std::endl
            << "  gamma = " << m_params.gamma << "," << std::endl
            << "  min_distance = " << m_min_distance_used
            << (m_explicit_min_distance ? "" : " (default)")
            << (m_explicit_min_distance && m_min_distance_used > m_params.min_distance
                    ? " (raised from " + std::to_string(m_params.min_distance) +
                          " to fit the sample budget)"
                    : "")
            << "," << std::endl
            << accuracy_string()
            << "  split = " << (m_params.split == vecsurf::SplitCriterion::Extrema
                                    ? "extrema" : "extrema+normals") << "," << std::endl
            << "  neighbors = " << (m_params.neighbors ? "true" : "false") << "," << std::endl
            << "  samples = " << s.samples << " (" << s.samples_u << " x " << s.samples_v
            << ")," << std::endl
            << "  dp = " << s.dp << "," << std::endl
            << "  depth = " << s.depth << " (max_depth = " << m_params.max_depth << "),"
            << std::endl
            << "  nodes = " << s.nodes << "," << std::endl
            << "  leaves = " << s.leaves << "," << std::endl
            << "  surface_leaves = " << s.surface_leaves << "," << std::endl
            << "  neighbor_leaves = " << s.neighbor_leaves << "," << std::endl
            << "  max_depth_leaves = " << s.max_depth_leaves << "," << std::endl
            << "  domains = " << m_tree.domains.size() << "," << std::endl
            << "  pieces = " << s.pieces << "," << std::endl
            << "  build_time = " << s.build_seconds << " s (step " << s.stage_seconds[0]
            << ", sampling " << s.stage_seconds[1] << ", extrema " << s.stage_seconds[2]
            << ", octree " << s.stage_seconds[3] << ", pieces " << s.stage_seconds[4]
            << ", neighbours " << s.stage_seconds[5] << ")," << std::endl
            << "  tree_memory = " << s.memory_bytes << " bytes," << std::endl
            << "  surface_area = " << m_surface_area << "," << std::endl
            << "  area_sampling = "
            << (m_area_distr.empty() ? std::string("none (not an emitter)")
                                     : "table of " + std::to_string(m_area_distr.size()) +
                                           " parameter cells")
            << "," << std::endl
#if defined(VECSURF_COUNTERS)
            << "  counters = packets " << vecsurf::counters.packets << " lanes "
            << vecsurf::counters.lanes << " domains " << vecsurf::counters.domains
            << " pieces " << vecsurf::counters.pieces << " newton " << vecsurf::counters.newton
            << " evals " << vecsurf::counters.evals << " hits " << vecsurf::counters.hits
            << " fails " << vecsurf::counters.fails << " beyond " << vecsurf::counters.beyond
            << " outside " << vecsurf::counters.outside << "," << std::endl
#endif
            << "  to_world = " << string::indent(m_to_world, 13) << "," << std::endl
            << "  " << string::indent(get_children_string()) << std::endl
            << "]";
        return oss.str();
    }

    MI_DECLARE_CLASS(VectorSurface)

private:
    struct WorldJets {
        Point3f p;
        Vector3f fu, fv, fuu, fuv, fvv;
    };

    /// F and its derivatives in world space, on the variant's own types.
    template <int Order> WorldJets world_jets(const Float &u, const Float &v) const {
        using J = vecsurf::Jet<Float, Order, JitMath<Float>>;
        J out[3];
        if constexpr (dr::is_jit_v<Float>) {
            std::vector<J> regs(m_surface.program.size());
            vecsurf::evaluate<Order, JitMath<Float>>(m_surface.program, u, v, regs.data(), out);
        } else {
            thread_local std::vector<J> regs;  // no allocation per interaction
            if (regs.size() < m_surface.program.size()) regs.resize(m_surface.program.size());
            vecsurf::evaluate<Order, JitMath<Float>>(m_surface.program, u, v, regs.data(), out);
        }
        const AffineTransform4f &M = m_to_world.value();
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

    /// (u, v) mapped to [0, 1]^2: the shape's uv.
    Point2f to_uv(const Float &u, const Float &v) const {
        return Point2f((u - (ScalarFloat) m_surface.u_min) *
                           (ScalarFloat) (1.0 / (m_surface.u_max - m_surface.u_min)),
                       (v - (ScalarFloat) m_surface.v_min) *
                           (ScalarFloat) (1.0 / (m_surface.v_max - m_surface.v_min)));
    }

    /// The inverse of to_uv, inside the parameter ranges.
    std::pair<Float, Float> from_uv(const Point2f &uv) const {
        return { dr::clip((ScalarFloat) m_surface.u_min +
                              uv.x() * (ScalarFloat) (m_surface.u_max - m_surface.u_min),
                          m_u_lo, m_u_hi),
                 dr::clip((ScalarFloat) m_surface.v_min +
                              uv.y() * (ScalarFloat) (m_surface.v_max - m_surface.v_min),
                          m_v_lo, m_v_hi) };
    }

    /// F_u x F_v (not normalized); where it vanishes (a pole), the one a hair inside.
    Vector3f normal_direction(const Float &u, const Float &v, const WorldJets &J) const {
        Vector3f N = dr::cross(J.fu, J.fv);
        if (!m_has_singular)
            return N;
        Mask singular = dr::squared_norm(N) <=
                        (ScalarFloat) (vecsurf::SingularRatio * vecsurf::SingularRatio) *
                            dr::squared_norm(J.fu) * dr::squared_norm(J.fv);
        if constexpr (!dr::is_jit_v<Float>) {
            if (dr::none(singular))
                return N;  // one ray at a time: evaluate F again only at a pole
        }
        // Where F_u x F_v vanishes (a pole), take the normal a hair inside
        Float eps_u = (ScalarFloat) (vecsurf::SingularNudge * (m_surface.u_max - m_surface.u_min)),
              eps_v = (ScalarFloat) (vecsurf::SingularNudge * (m_surface.v_max - m_surface.v_min));
        Float cu = (ScalarFloat) (0.5 * (m_surface.u_min + m_surface.u_max)),
              cv = (ScalarFloat) (0.5 * (m_surface.v_min + m_surface.v_max));
        Float u2 = u + dr::select(u < cu, eps_u, -eps_u),
              v2 = v + dr::select(v < cv, eps_v, -eps_v);
        WorldJets K = world_jets<1>(u2, v2);
        return dr::select(singular, dr::cross(K.fu, K.fv), N);
    }

    /// The source of gamma and min_distance, and the surface's world bounds
    /// (on a 65 x 65 grid: what the package's loader measures viewing distances to).
    std::string accuracy_string() const {
        std::ostringstream oss;
        if (!m_accuracy_source.empty())
            oss << "  accuracy_source = \"" << m_accuracy_source << "\"," << std::endl;
        vecsurf::Vec3 lo, hi;
        if (m_surface.grid_bounds(65, lo, hi))
            oss << "  surface_bounds = [" << lo.x << ", " << lo.y << ", " << lo.z << "] - ["
                << hi.x << ", " << hi.y << ", " << hi.z << "]," << std::endl;
        return oss.str();
    }

    template <typename Ray3fP> static vecsurf::RayD to_double(const Ray3fP &ray, size_t i) {
        vecsurf::RayD r;
        for (int a = 0; a < 3; ++a) {
            r.o[a] = (double) ray.o[a].entry(i);
            r.d[a] = (double) ray.d[a].entry(i);
        }
        r.maxt = (double) ray.maxt.entry(i);
        return r;
    }

    static vecsurf::RayD to_double(const ScalarRay3f &ray) {
        vecsurf::RayD r;
        for (int a = 0; a < 3; ++a) {
            r.o[a] = (double) ray.o[a];
            r.d[a] = (double) ray.d[a];
        }
        r.maxt = (double) ray.maxt;
        return r;
    }

    /// Read a JIT array to the host (broadcasting a width-1 array to n entries).
    template <typename T> static std::vector<dr::scalar_t<T>> to_host(const T &x, size_t n) {
        auto a = dr::detach(x);
        dr::make_opaque(a);
        dr::sync_thread();
        std::vector<dr::scalar_t<T>> out(n);
        size_t w = dr::width(a);
        if (w == 1) {
            dr::scalar_t<T> value;
            dr::store(&value, a);
            std::fill(out.begin(), out.end(), value);
        } else {
            dr::store(out.data(), a);
        }
        return out;
    }

    template <typename FloatP, typename Ray3fP>
    std::tuple<dr::mask_t<FloatP>, FloatP, Point<FloatP, 2>, dr::uint32_array_t<FloatP>,
               dr::uint32_array_t<FloatP>>
    intersect_tree_jit(const Ray3fP &ray, dr::mask_t<FloatP> active) const {
        using UInt32P = dr::uint32_array_t<FloatP>;
        using UInt32D = dr::detached_t<UInt32P>;
        using FloatD = dr::detached_t<FloatP>;
        size_t n = dr::width(ray.o, ray.d, ray.maxt, active);
        std::vector<std::vector<float>> c;
        for (int a = 0; a < 3; ++a) c.push_back(to_host(ray.o[a], n));
        for (int a = 0; a < 3; ++a) c.push_back(to_host(ray.d[a], n));
        std::vector<float> maxt = to_host(ray.maxt, n);
        std::vector<uint32_t> act = to_host(dr::select(active, UInt32D(1), UInt32D(0)), n);

        std::vector<float> t(n, dr::Infinity<float>), u(n, 0.f), v(n, 0.f);
        std::vector<uint32_t> valid(n, 0), prim(n, 0);
        auto work = [&](size_t b, size_t e) {
            for (size_t i = b; i < e; ++i) {
                if (!act[i]) continue;
                vecsurf::RayD r;
                r.o = vecsurf::Vec3(c[0][i], c[1][i], c[2][i]);
                r.d = vecsurf::Vec3(c[3][i], c[4][i], c[5][i]);
                r.maxt = maxt[i];
                vecsurf::Hit h = m_iteration->intersect_tree(r);
                if (!h.valid()) continue;
                t[i] = (float) h.t;
                u[i] = (float) h.u;
                v[i] = (float) h.v;
                valid[i] = 1;
                prim[i] = h.domain;
            }
        };
        size_t threads = std::max(1u, std::thread::hardware_concurrency());
        if (n < 1024) threads = 1;
        std::vector<std::thread> pool;
        for (size_t k = 0; k < threads; ++k)
            pool.emplace_back(work, n * k / threads, n * (k + 1) / threads);
        for (auto &th : pool) th.join();

        FloatP tt = FloatP(dr::load<FloatD>(t.data(), n));
        Point<FloatP, 2> uv(FloatP(dr::load<FloatD>(u.data(), n)),
                            FloatP(dr::load<FloatD>(v.data(), n)));
        UInt32P vv = UInt32P(dr::load<UInt32D>(valid.data(), n));
        UInt32P pp = UInt32P(dr::load<UInt32D>(prim.data(), n));
        return { vv != 0u, tt, uv, UInt32P((uint32_t) -1), pp };
    }

    vecsurf::Surface m_surface;
    vecsurf::TreeParameters m_params;
    vecsurf::Tree m_tree;
    std::unique_ptr<vecsurf::DomainIteration> m_iteration;
    std::string m_expr[3];
    double m_surface_area = 0;
    vecsurf::AreaCells m_area_cells;
    DiscreteDistribution<Float> m_area_distr;  ///< empty unless the shape emits
    double m_min_distance_used = 0;
    bool m_explicit_min_distance = false;
    std::string m_accuracy_source;  ///< where gamma and min_distance came from
    bool m_has_singular = false;
    bool m_flip_normals = false;
    bool m_compute_all = false;  ///< fill every field whatever the ray flags ask
    ScalarFloat m_u_lo = 0, m_u_hi = 1, m_v_lo = 0, m_v_hi = 1;

    MI_TRAVERSE_CB(Base)
};

MI_EXPORT_PLUGIN(VectorSurface)
NAMESPACE_END(mitsuba)
