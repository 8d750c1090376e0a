#include <mitsuba/core/fwd.h>
#include <mitsuba/core/properties.h>
#include <mitsuba/core/transform.h>
#include <mitsuba/core/distr_1d.h>
#include <mitsuba/core/util.h>
#include <mitsuba/render/fwd.h>
#include <mitsuba/render/interaction.h>
#include <mitsuba/render/shape.h>
#include <mitsuba/render/srgb.h>

#include "sampling/area_sampling.h"
#include "trace/figure_interaction.h"
#include "trace/hit_encoding.h"
#include "sampling/silhouette.h"
#include "sampling/solid_angle.h"
#include "tree/surface_bounds.h"
#include "tree/tree_cache.h"
#include "surfaces/compiled_formula.h"
#include "surfaces/surface_properties.h"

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
iteration solves o + t d = F(u, v). Each piece's answer is proved by interval
Newton (Krawczyk's test on bounds of the derivatives, with a subdividing search
where it cannot decide), so that the hit is the nearest root on any C^1 surface
(docs/robustness.md states the guarantee and its limits).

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
   - The parameter ranges; a string holds a constant expression such as ``2*pi``,
     evaluated once, at load time, with the constants' values then: the ranges are
     neither exposed nor differentiable. (Default: 0 and 1 for both parameters)

 * - x1, y1, z1, u_min1, ..., x2, ...
   - |string|
   - Further surfaces of the same figure, numbered from 1 without gaps: one tree holds
     them all (the paper's list L_surf). Each has the parameters of the first with its
     number appended; the named constants are shared.

 * - filename
   - |string|
   - Instead of expressions: a figure of Bezier patches of any degree (1 to 15 per
     direction) in the BPT text layout (the number of patches; then per patch its
     degrees "m n" and (m+1)(n+1) lines "x y z", row by row, a row running along u).
     Each patch is a surface on [0, 1]^2 with exact Bernstein derivatives; Newell's
     teapot (``scenes/teapot.bpt``) has outward normals in this reading.
     Or a CAD part (a file beginning ``vecsurf-part``, written by ``python -m vecsurf
     import part.step``; docs/cad.md): trimmed faces, each expressions in the face's
     (u, v) or rational Bezier patches, whose hits count only inside the face's trim
     loops or within its tolerance of them. The face colours of the STEP file are the
     shape attribute ``face_color`` (Mitsuba's ``mesh_attribute`` texture reads it).

 * - (any other name)
   - |float|
   - A named constant usable in x, y, z and in the ranges (for example ``R``, ``r``),
     shared by all surfaces of a figure. The programs load it as a parameter: in
     ``mi.traverse`` under its own name (``torus.R``), editable (the tree is rebuilt)
     and differentiable. A power whose exponent holds one (``u^n``) is
     ``exp(n log u)``, defined for u > 0; write a number for an exact integer power.
   - |exposed|, |differentiable|, |discontinuous|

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
   - Half-angle in radians of the normal cone for ``split="extrema+normals"``,
     judged in domains larger than 16 L_min gamma and in the octree's first four
     levels. (Default: 0.25)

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

 * - emitter_sampling
   - |string|
   - With an area emitter inside the shape: how directions towards it are sampled.
     ``solid_angle``: by the solid angle its parts subtend from the shading point (a
     quadtree of parameter cells walked by importance, exact density; see
     ``sampling/solid_angle.h``). ``area``: Mitsuba's conversion of positions sampled
     by area. A CAD part samples by area. (Default: ``solid_angle``)

 * - compile_formula
   - |bool|
   - Evaluate F, F_u, F_v in the ray intersection through native code compiled
     at load time by the LLVM that Dr.Jit loads (``surfaces/compiled_formula.h``;
     checked against the interpreter before use). |false|, or no LLVM 16 or newer:
     the expression interpreter. ``str(shape)`` says which (``formula = ...``).
     (Default: |true|)

 * - traversal_only
   - |bool|
   - For benchmarks: every ray walks the tree as usual, but every domain
     reports no hit, so the shape is invisible and a render times the walk
     and Mitsuba's callback alone. (Default: |false|)

 * - spawn_origins
   - |bool|
   - Each thread keeps the shape's last hit per lane of its ray packets, so that
     the shadow rays and bounces a path spawns there start from F evaluated once
     at that hit (``OriginLanes`` in ``tree_traversal.h``). |false| for
     benchmarks and tests: every spawned ray finds its origin's point itself.
     The answers are the same. (Default: |true|)

 * - support_proof
   - |bool|
   - A ray that starts on a part of the surface the whole figure keeps to one side
     of the tangent plane of, and leaves on the other side (a silhouette ray of the
     projective integrators, a bounce off a convex part), is answered by that plane
     without a walk (``support_proof.h``; ``str(shape)`` says which cells it covers).
     |false| for tests and benchmarks: the walk answers every ray. The answers are
     the same. (Default: |true|)

 * - to_world
   - |transform|
   - Object to world transformation: any affine map, non-uniform scales and shears
     included. The tree is built in world space (and again when it changes).
     (Default: none)
   - |exposed|, |differentiable|, |discontinuous|

As an area light (``<emitter type="area"/>`` inside the shape) it works with every
integrator: positions are sampled by area from a table of 64 x 64 parameter cells
weighted by their areas (the cells ``surface_area()`` integrates), uniform in (u, v)
inside a cell; ``pdf_position`` reads ``uv``, which every interaction fills; a
textured radiance samples through ``eval_parameterization``. The same table places the
points of interior silhouettes (below); ``str(shape)`` says whether the shape samples
positions.

The preliminary hit carries the surface and its (u, v) in ``prim_uv``, as fixed-point
numbers (see ``hit_encoding.h``: read ``si.uv`` and ``si.prim_index`` instead); ``uv`` is (u, v) mapped to [0, 1]^2, ``n`` is
F_u x F_v normalized, ``dp_du``/``dp_dv`` are the derivatives with respect to that
``uv`` (only when the ray flags ask for them or for a shading frame), and
``dn_du``/``dn_dv`` come from exact second derivatives when the ray flags ask for them. ``prim_index`` of the interaction is the surface that was hit
(0 for a single surface; for a patch file, the patch's place in the file). A figure of
N surfaces lays their uv squares side by side: surface k's (u, v) maps to
``uv = ((k + (u - u_min)/(u_max - u_min)) / N, (v - v_min)/(v_max - v_min))``, and
``eval_parameterization(uv)`` returns the point of that uv. Where F_u x F_v vanishes (a
pole, a patch edge collapsed to one point) the normal is taken a hair inside the
parameter rectangle: the limit normal, never NaN. The shape is one primitive of the
scene's Embree BVH: a ray that enters its box walks the classification tree's octree
front to back (``tree_traversal.h``) and runs the per-domain iteration in the leaves it
meets, until no box begins before the nearest root found; a shadow ray spawned into a
closed surface (one untrimmed surface whose parameters wrap or collapse) is blocked by
parity without a walk (``inside_proof.h``), and a ray spawned from a cell whose tangent
planes the whole figure keeps to one side of, leaving on the other side, misses it by
that plane, tried before any walk (``support_proof.h``). The last 8 trees used outlive
their shapes (64 MiB at most), so that a scene loaded again builds nothing. Direct calls
(``shape.ray_intersect(ray)``, ``ray_test``, ``ray_intersect_preliminary``) walk the
same tree in every variant and return the scene's hit. The ``cuda_*`` variants cannot
trace it (see below). ``bbox()`` is the surface's own bounds (each coordinate's
extremes, by Newton's method from a grid); Embree reads the tree's conservative box.

In the ``*_ad_*`` variants the interaction is attached to the AD graph: ``t``, ``p``,
``n``, ``uv``, ``dp_du``, ``dp_dv``, ``dn_du``, ``dn_dv`` and the shading frame carry
derivatives with respect to the ray, ``to_world`` and the named constants, by implicit
differentiation at the root the (detached) search found; ``RayFlags::DetachShape``
and ``FollowShape`` behave as on Mitsuba's shapes, and ``differential_motion`` moves
the point of fixed ``uv``. Edits through ``mi.traverse`` rebuild the tree only when
``to_world`` or a constant changed value; ``str(shape)`` counts the ``builds``.

For the projective integrators (``direct_projective``, ``prb_projective``) the shape
hands out its silhouettes (``silhouette.h``): interior ones, where a ray grazes the
surface (points by area, directions in the tangent plane, the normal curvature as the
local term), and perimeter ones along the edges of a parameter rectangle that are
neither wrapped, nor collapsed, nor shared with another surface of the figure. Seen
from the camera, ``precompute_silhouette`` finds the contour n . (F - V) = 0 as chords
on a 128 x 128 grid of each surface's parameters (fewer per surface for a figure), and
``sample_precomputed_silhouette`` carries a point of a chord onto the contour, with the
exact density per unit length. ``str(shape)`` says which kinds it has.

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

template <typename Float, typename Spectrum>
class VectorSurface final : public Shape<Float, Spectrum> {
public:
    MI_IMPORT_BASE(Shape, m_to_world, m_is_instance, m_shape_type, m_discontinuity_types,
                   initialize, mark_dirty, get_children_string, parameters_grad_enabled)
    MI_IMPORT_TYPES()

    using typename Base::ScalarSize;
    using typename Base::ScalarIndex;

    /// Samples the default min_distance may use (see the parameter table).
    static constexpr uint64_t DefaultSampleBudget = 1ull << 21;

    static constexpr const char *NotFinite =
        "the surface is not finite everywhere on its parameter ranges: an expression is "
        "undefined there (sqrt or log of a negative value, division by zero, ...). Restrict "
        "u_min/u_max/v_min/v_max";

private:
    using Ranges = typename FigureInteraction<Float, Spectrum>::Ranges;
    using ParameterPoint = typename FigureInteraction<Float, Spectrum>::ParameterPoint;
    using WorldJets = typename FigureInteraction<Float, Spectrum>::WorldJets;
    using Theta = typename FigureInteraction<Float, Spectrum>::Theta;
    using Silhouettes = FigureSilhouettes<Float, Spectrum>;

    size_t surface_count() const { return m_figure.surfaces.size(); }
    const vecsurf::Tree &tree() const { return m_shared->tree; }

    /// What F depends on besides (u, v), as the interaction reads it.
    Theta theta() const { return { m_to_world.value(), m_constants }; }

    /// Per surface of a part: its face's colour (linear RGB; a face without
    /// one is light grey) and the colour's spectral upsampling coefficients.
    static constexpr float NoColor = 0.8f;
    void upload_face_colors() {
        if (!m_figure.is_part()) return;
        std::vector<ScalarFloat> rgb, coeff;
        for (const auto &s : m_figure.surfaces) {
            int32_t c = m_figure.faces[s.face].color;
            ScalarColor3f v(NoColor);
            if (c >= 0)
                for (int a = 0; a < 3; ++a) v[a] = (ScalarFloat) m_figure.colors[c][a];
            dr::Array<float, 3> k = is_spectral_v<Spectrum> ? srgb_model_fetch(Color<float, 3>(v))
                                                               : dr::Array<float, 3>(0.f);
            for (int a = 0; a < 3; ++a) { rgb.push_back(v[a]); coeff.push_back((ScalarFloat) k[a]); }
        }
        m_face_rgb = dr::load<DynamicBuffer<Float>>(rgb.data(), rgb.size());
        m_face_coeff = dr::load<DynamicBuffer<Float>>(coeff.data(), coeff.size());
    }
    Color3f face_values(const DynamicBuffer<Float> &buf, const SurfaceInteraction3f &si, Mask active) const {
        UInt32 k = dr::minimum(UInt32(si.prim_index), (uint32_t) (surface_count() - 1)) * 3u;
        return { dr::gather<Float>(buf, k, active), dr::gather<Float>(buf, k + 1u, active),
                 dr::gather<Float>(buf, k + 2u, active) };
    }
    Color3f face_color(const SurfaceInteraction3f &si, Mask active) const {
        return face_values(m_face_rgb, si, active);
    }

public:

    VectorSurface(const Properties &props) : Base(props) {
        if constexpr (dr::is_cuda_v<Float>)
            Throw("vectorsurface: the cuda_* variants cannot trace this shape: Mitsuba 3.9.1 "
                  "has OptiX intersection programs only for its built-in shapes, none for a "
                  "shape built outside Mitsuba. Use a CPU variant: llvm_ad_rgb, llvm_ad_mono, "
                  "llvm_ad_spectral (and _polarized), or scalar_rgb, scalar_spectral, "
                  "scalar_spectral_polarized.");

        m_options.flip_normals = props.get<bool>("flip_normals", false);
        m_options.compute_all = props.get<bool>("compute_all", false);
        m_traversal_only = props.get<bool>("traversal_only", false);
        m_spawn_origins = props.get<bool>("spawn_origins", true);
        m_support_proof = props.get<bool>("support_proof", true);
        std::string emitter_sampling = props.get<std::string>("emitter_sampling", "solid_angle");
        if (emitter_sampling != "solid_angle" && emitter_sampling != "area")
            Throw("vectorsurface: parameter 'emitter_sampling' is \"%s\": give \"solid_angle\" "
                  "(the default) or \"area\"", emitter_sampling);
        m_sample_solid_angle = emitter_sampling == "solid_angle";
        m_figure = read_figure(props, "vectorsurface");
        compile_formulas(props.get<bool>("compile_formula", true));
        for (double c : m_figure.constant_values()) m_constants.push_back(Float((ScalarFloat) c));
        for (Float &c : m_constants) dr::make_opaque(c);  // an edit must not recompile kernels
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

    /// Native code for every expression surface (compiled_formula.h), or the
    /// interpreter where that is asked for or LLVM cannot give it.
    void compile_formulas(bool compile) {
        size_t compiled = 0, expressions = 0;
        std::string status, failure;
        for (auto &s : m_figure.surfaces) {
            if (s.is_patch) continue;
            ++expressions;
            std::string why;
            if (!compile) continue;
            if (vecsurf::compile_formula(s, &why)) {
                ++compiled;
                status = why;
            } else {
                failure = why;
            }
        }
        if (expressions == 0) m_formula = "none (Bezier patches)";
        else if (!compile) m_formula = "interpreted (compile_formula = false)";
        else if (compiled == expressions) m_formula = status;
        else {
            m_formula = "interpreted (" + failure + ")";
            // With an LLVM at hand a formula left to the interpreter is a bug of ours
            if (vecsurf::FormulaCompiler::get().available()) Log(Warn, "vectorsurface: %s", failure);
        }
    }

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

    /// Build the classification tree for the current to_world and constants.
    void build() {
        std::vector<vecsurf::Surface> &surfaces = m_figure.surfaces;
        for (auto &s : surfaces) set_to_world(s, m_to_world.scalar());
        // The tree is built without to_world's translation (and shared), so
        // everything it depends on is found on the surfaces placed that way
        std::vector<vecsurf::Surface> moved = surfaces;
        for (int a = 0; a < 3; ++a) m_offset[a] = surfaces[0].to_world[a][3];
        for (auto &s : moved)
            for (int a = 0; a < 3; ++a) s.to_world[a][3] = 0.0;

        // Refused before the tree, too: a curve's tree, split on the noise of
        // its rounding, can take seconds
        vecsurf::AreaCells cells = vecsurf::integrate_cell_areas(surfaces, AreaCellsPerSide());
        vecsurf::Vec3 lo, hi;
        if (std::isfinite(cells.total) && vecsurf::figure_bounds(surfaces, lo, hi) &&
            vecsurf::norm(hi - lo) > 0 && std::isfinite(vecsurf::norm(hi - lo)))
            refuse_without_area(cells.total, vecsurf::norm(hi - lo));

        vecsurf::TreeParameters params = m_params;
        try {
            for (size_t k = 0; k < moved.size(); ++k) {
                moved[k].detect_edges();
                surfaces[k].wrap_u = moved[k].wrap_u;
                surfaces[k].wrap_v = moved[k].wrap_v;
                std::copy(moved[k].collapsed, moved[k].collapsed + 4, surfaces[k].collapsed);
                std::copy(moved[k].sweep, moved[k].sweep + 4, surfaces[k].sweep);
            }
            if (!m_explicit_min_distance) {
                params.min_distance = bbox_diagonal_estimate(moved);
                params.default_sample_budget = DefaultSampleBudget;
            } else if (!m_accuracy_source.empty()) {
                params.default_sample_budget = DefaultSampleBudget;  // derived, not asked for
            }
            m_shared = vecsurf::shared_tree(std::move(moved), params, &m_tree_built);
            if (!vecsurf::SurfaceBounds::figure(surfaces, m_surface_bounds))
                throw vecsurf::TreeError(NotFinite);
        } catch (const vecsurf::TreeError &e) {
            Throw("vectorsurface: %s", e.what());
        }
        m_min_distance_used = tree().stats.min_distance;
        m_encoding = std::make_unique<vecsurf::HitEncoding>(surfaces.size());
        refuse_without_area(cells.total, tree().scale);
        m_area_cells = std::move(cells);
        m_surface_area = m_area_cells.total;
        m_interaction.upload(surfaces);
        m_area_sampler.build(m_area_cells);  // positions of an emitter, interior silhouettes
        m_silhouettes.upload(surfaces, m_interaction, m_area_sampler);
        if (this->is_emitter() && m_sample_solid_angle)  // directions by solid angle (solid_angle.h)
            m_solid_angle.build(surfaces, m_options.flip_normals);
        upload_face_colors();
        m_discontinuity_types = m_silhouettes.types();
        m_shape_type = m_silhouettes.projection_type();
        m_built_to_world = m_to_world.scalar();
        ++m_builds;
    }

    static void refuse_without_area(double area, double box_size) {
        // An area below 1e-20 of the box's squared size is none to single precision
        // (the area table Mitsuba samples): a surface flattened to a curve
        if (!(area > 1e-20 * box_size * box_size) || !std::isfinite(area))
            Throw("vectorsurface: the surface has no area (%g against a box of size %g: F_u x "
                  "F_v = 0 everywhere on its ranges, or nearly, so that x, y and z describe a "
                  "curve or a point, not a surface); check that x, y and z depend on both u and v",
                  area, box_size);
    }

    static double bbox_diagonal_estimate(const std::vector<vecsurf::Surface> &surfaces) {
        vecsurf::Vec3 lo, hi;
        if (!vecsurf::figure_bounds(surfaces, lo, hi))
            throw vecsurf::TreeError(NotFinite);
        double d = vecsurf::norm(hi - lo);
        if (!(d > 0) || !std::isfinite(d))
            throw vecsurf::TreeError("the bounding box of the surface is degenerate or infinite");
        return d;
    }

    /// Area cells per parameter per surface: 64 x 64 for a single surface, 16 x 16
    /// per surface of a figure (the cells surface_area() integrates and an area
    /// emitter samples).
    int AreaCellsPerSide() const { return m_figure.surfaces.size() > 1 ? 16 : 64; }

    /// to_world and every named constant, by its own name; both move the
    /// surface and so its silhouettes (Discontinuous, as on Mitsuba's shapes).
    void traverse(TraversalCallback *cb) override {
        Base::traverse(cb);
        const auto flags = ParamFlags::Differentiable | ParamFlags::Discontinuous;
        cb->put("to_world", m_to_world, flags);
        for (size_t k = 0; k < m_constants.size(); ++k)
            cb->put(m_figure.constant_names[k], m_constants[k], flags);
    }

    /// The tree is rebuilt only when the values of to_world or of a constant
    /// differ from those it was built for (not for a BSDF, nor for a value
    /// that only gained gradients). A value that makes the surface undefined
    /// is refused with the error loading gives, and the shape keeps its
    /// previous values.
    void parameters_changed(const std::vector<std::string> &keys) override {
        bool all = keys.empty();
        std::vector<double> values = m_figure.constant_values(), previous = values;
        bool changed = false;
        for (size_t k = 0; k < m_constants.size(); ++k) {
            if (!all && !string::contains(keys, m_figure.constant_names[k])) continue;
            size_t width = dr::width(m_constants[k]);
            if (width != 1) {
                restore(previous);
                Throw("vectorsurface: the constant '%s' must hold one value (it holds %zu); "
                      "the shape keeps its previous values", m_figure.constant_names[k], width);
            }
            dr::make_opaque(m_constants[k]);
            ScalarFloat x = scalar_value(m_constants[k]);
            if (x != (ScalarFloat) values[k]) {
                values[k] = (double) x;
                changed = true;
            }
        }
        if (all || string::contains(keys, "to_world")) {
            m_to_world = m_to_world.value().update();
            changed |= !same_matrix(m_to_world.scalar(), m_built_to_world);
        }
        if (changed) {
            if constexpr (dr::is_llvm_v<Float>)
                dr::sync_thread();  // running kernels may still read the tree
            m_figure.set_constant_values(values);
            try {
                build();
            } catch (const std::exception &e) {
                std::string what = e.what() + edit_string(previous, values);
                restore(previous);
                build();
                throw std::runtime_error(what);
            }
            mark_dirty();
        }
        Base::parameters_changed(keys);
    }

    bool parameters_grad_enabled() const override { return theta().grad_enabled(); }

    /// Back to the values of the last tree built (an edit was refused).
    void restore(const std::vector<double> &previous) {
        m_figure.set_constant_values(previous);
        for (size_t k = 0; k < m_constants.size(); ++k)
            m_constants[k] = dr::opaque<Float>((ScalarFloat) previous[k]);
        m_to_world = m_built_to_world;
    }

    /// What an edit that was refused had set, for the error message.
    std::string edit_string(const std::vector<double> &previous,
                            const std::vector<double> &values) const {
        std::ostringstream oss;
        oss << " (set through mi.traverse:";
        for (size_t k = 0; k < values.size(); ++k)
            if (values[k] != previous[k])
                oss << " " << m_figure.constant_names[k] << " = " << values[k];
        if (!same_matrix(m_to_world.scalar(), m_built_to_world))
            oss << " to_world";
        oss << "; the shape keeps its previous values)";
        return oss.str();
    }

    static ScalarFloat scalar_value(const Float &x) {
        if constexpr (dr::is_jit_v<Float>)
            return dr::slice<ScalarFloat>(x);
        else
            return x;
    }

    static bool same_matrix(const ScalarAffineTransform4f &a, const ScalarAffineTransform4f &b) {
        for (size_t r = 0; r < 4; ++r)
            for (size_t c = 0; c < 4; ++c)
                if (a.matrix(r, c) != b.matrix(r, c)) return false;
        return true;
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

    /// The surface's own bounds (surface_bounds.h): what the scene's bounds
    /// and Mitsuba's tests read.
    ScalarBoundingBox3f bbox() const override { return to_bbox(m_surface_bounds); }

    /// What Embree's bounds callback reads for the one primitive (the shape
    /// walks its own tree, tree_traversal.h): conservative, the bounds of every
    /// domain's box grown by the margin and met with the bounds of its pieces,
    /// outside which no root is accepted.
    ScalarBoundingBox3f bbox(ScalarIndex) const override {
        const vecsurf::Box &b = m_shared->traversal->bounds();
        return to_bbox({ b.lo + m_offset, b.hi + m_offset });
    }

    ScalarSize primitive_count() const override { return 1; }

    Float surface_area() const override { return Float((ScalarFloat) m_surface_area); }

    bool has_flipped_normals() const override { return m_options.flip_normals; }

    // =============================================================
    //! @{ \name Attributes: a CAD part's face colours
    // =============================================================

    /// "face_color": the colour the STEP file gives the hit's face (the
    /// `mesh_attribute` texture reads it, docs/cad.md).
    static constexpr std::string_view FaceColor = "face_color";

    Mask has_attribute(std::string_view name, Mask active) const override {
        if (name == FaceColor && m_figure.is_part()) return true;
        return Base::has_attribute(name, active);
    }

    UnpolarizedSpectrum eval_attribute(std::string_view name, const SurfaceInteraction3f &si,
                                       Mask active) const override {
        if (name != FaceColor || !m_figure.is_part()) return Base::eval_attribute(name, si, active);
        if constexpr (is_monochromatic_v<Spectrum>) {
            return luminance(face_color(si, active));
        } else if constexpr (is_rgb_v<Spectrum>) {
            return face_color(si, active);
        } else {
            Color3f coeff = face_values(m_face_coeff, si, active);
            return srgb_model_eval<UnpolarizedSpectrum>(coeff, si.wavelengths);
        }
    }

    Float eval_attribute_1(std::string_view name, const SurfaceInteraction3f &si,
                           Mask active) const override {
        if (name != FaceColor || !m_figure.is_part()) return Base::eval_attribute_1(name, si, active);
        return luminance(face_color(si, active));
    }

    Color3f eval_attribute_3(std::string_view name, const SurfaceInteraction3f &si,
                             Mask active) const override {
        if (name != FaceColor || !m_figure.is_part()) return Base::eval_attribute_3(name, si, active);
        return face_color(si, active);
    }

    //! @}
    // =============================================================

    // =============================================================
    //! @{ \name Sampling positions (area emitters)
    // =============================================================

    void require_area_sampling() const {
        if (!this->is_emitter())
            Throw("vectorsurface: positions are sampled only on a shape that carries an "
                  "emitter (<emitter type=\"area\"/> inside the shape)");
    }

    PositionSample3f sample_position(Float time, const Point2f &sample,
                                     Mask active) const override {
        MI_MASK_ARGUMENT(active);
        require_area_sampling();
        auto [q, cell_pmf] = m_area_sampler.sample(m_interaction, sample, active);
        WorldJets J = m_interaction.template world_jets<1>(q.u, q.v, q.surface, theta(), active);
        Vector3f N = m_interaction.normal_direction(q.u, q.v, q.surface, q.R, J, theta(), active);

        PositionSample3f ps = dr::zeros<PositionSample3f>();
        ps.p = J.p;
        ps.n = Normal3f(N * dr::rcp(dr::norm(N)));
        if (m_options.flip_normals)
            ps.n = -ps.n;
        ps.uv = m_interaction.to_uv(q.u, q.v, q.surface, q.R);
        ps.time = time;
        ps.pdf = m_area_sampler.density(cell_pmf, q, J.fu, J.fv);
        ps.delta = false;
        return ps;
    }

    /// A point by the solid angle its part of the figure subtends from it.p
    /// (solid_angle.h); area sampling where the figure has trims.
    DirectionSample3f sample_direction(const Interaction3f &it, const Point2f &sample,
                                       Mask active) const override {
        MI_MASK_ARGUMENT(active);
        if (!m_solid_angle.enabled()) return Base::sample_direction(it, sample, active);
        auto [q, prob] = m_solid_angle.sample(m_interaction, dr::detach(it.p), sample, active);
        WorldJets J = m_interaction.template world_jets<1>(q.u, q.v, q.surface, theta(), active);
        Vector3f N = m_interaction.normal_direction(q.u, q.v, q.surface, q.R, J, theta(), active);
        DirectionSample3f ds = dr::zeros<DirectionSample3f>();
        ds.p = J.p;
        ds.n = Normal3f(N * dr::rcp(dr::norm(N)));
        if (m_options.flip_normals)
            ds.n = -ds.n;
        ds.uv = m_interaction.to_uv(q.u, q.v, q.surface, q.R);
        ds.time = it.time;
        ds.delta = false;
        ds.d = ds.p - it.p;
        Float dist2 = dr::squared_norm(ds.d);
        ds.dist = dr::sqrt(dist2);
        ds.d *= dr::rcp(ds.dist);
        Float cos = dr::abs_dot(ds.d, ds.n);
        Float density = m_solid_angle.density(prob, q, J.fu, J.fv);
        ds.pdf = dr::select(active && cos > 0.f, density * dist2 / cos, 0.f);
        return ds;
    }

    Float pdf_direction(const Interaction3f &it, const DirectionSample3f &ds,
                        Mask active) const override {
        MI_MASK_ARGUMENT(active);
        if (!m_solid_angle.enabled()) return Base::pdf_direction(it, ds, active);
        ParameterPoint q = m_interaction.from_uv(ds.uv, active);
        Float prob = m_solid_angle.probability(dr::detach(it.p), q, active);
        WorldJets J = m_interaction.template world_jets<1>(q.u, q.v, q.surface, theta(), active);
        Float cos = dr::abs_dot(ds.d, ds.n);
        Float density = m_solid_angle.density(prob, q, J.fu, J.fv);
        return dr::select(active && cos > 0.f, density * dr::squared_norm(ds.p - it.p) / cos, 0.f);
    }

    /// Reads ps.uv, which the interaction always fills.
    Float pdf_position(const PositionSample3f &ps, Mask active) const override {
        MI_MASK_ARGUMENT(active);
        require_area_sampling();
        ParameterPoint q = m_interaction.from_uv(ps.uv, active);
        Float cell_pmf = m_area_sampler.cell_pmf(q, active);
        WorldJets J = m_interaction.template world_jets<1>(q.u, q.v, q.surface, theta(), active);
        return dr::select(active, m_area_sampler.density(cell_pmf, q, J.fu, J.fv), 0.f);
    }

    //! @}
    // =============================================================

    // =============================================================
    //! @{ \name Silhouettes (projective integrators, silhouette.h)
    // =============================================================

    SilhouetteSample3f sample_silhouette(const Point3f &sample, uint32_t flags,
                                         Mask active) const override {
        MI_MASK_ARGUMENT(active);
        return m_silhouettes.sample(sample, flags, theta(), this, active);
    }

    Point3f invert_silhouette_sample(const SilhouetteSample3f &ss, Mask active) const override {
        MI_MASK_ARGUMENT(active);
        return m_silhouettes.invert(ss, theta(), active);
    }

    SilhouetteSample3f primitive_silhouette_projection(const Point3f &viewpoint,
                                                       const SurfaceInteraction3f &si,
                                                       uint32_t flags, Float /* sample */,
                                                       Mask active) const override {
        MI_MASK_ARGUMENT(active);
        return m_silhouettes.project(viewpoint, si, flags, theta(), this, active);
    }

    std::tuple<DynamicBuffer<UInt32>, DynamicBuffer<Float>>
    precompute_silhouette(const ScalarPoint3f &viewpoint) const override {
        return m_silhouettes.precompute(viewpoint);
    }

    SilhouetteSample3f sample_precomputed_silhouette(const Point3f &viewpoint, UInt32 index,
                                                     Float sample, Mask active) const override {
        MI_MASK_ARGUMENT(active);
        return m_silhouettes.sample_precomputed(viewpoint, index, sample, theta(), this, active);
    }

    //! @}
    // =============================================================

    // =============================================================
    //! @{ \name Ray tracing routines
    // =============================================================

    /// The calling thread's last hits per packet lane (tree_traversal.h).
    static vecsurf::OriginLanes &origin_lanes() {
        static thread_local vecsurf::OriginLanes lanes;
        return lanes;
    }

    /// One ray through the whole tree: (valid, t, the encoded prim_uv). In
    /// `lanes` (if given) lane i keeps its hit for the rays spawned there.
    bool trace(const vecsurf::RayD &ray, bool any_hit, float &t, float uv[2],
               vecsurf::OriginLanes *lanes = nullptr, size_t i = 0) const {
        vecsurf::RayD r = ray;
        r.o = r.o - m_offset;  // into the tree's frame
        const vecsurf::TreeTraversal &walk = *m_shared->traversal;
        vecsurf::Hit h = lanes ? lanes->intersect(walk, i, r, any_hit, m_traversal_only, m_support_proof)
                               : walk.intersect(r, any_hit, m_traversal_only, nullptr, m_support_proof);
        if (!h.valid()) return false;
        uint32_t surface = tree().domains[h.domain].surface;
        const vecsurf::Surface &S = m_figure.surfaces[surface];
        t = (float) h.t;
        m_encoding->encode(surface, (h.u - S.u_min) / (S.u_max - S.u_min),
                           (h.v - S.v_min) / (S.v_max - S.v_min), uv);
        return true;
    }

    /// Every call, from Embree (one primitive: prim_index is 0) or direct,
    /// walks the whole tree for each ray.
    template <typename FloatP, typename Ray3fP>
    std::tuple<dr::mask_t<FloatP>, FloatP, Point<FloatP, 2>, dr::uint32_array_t<FloatP>,
               dr::uint32_array_t<FloatP>>
    ray_intersect_preliminary_impl(const Ray3fP &ray, ScalarIndex /* prim_index */,
                                   dr::mask_t<FloatP> active, bool any_hit = false) const {
        using MaskP = dr::mask_t<FloatP>;
        using UInt32P = dr::uint32_array_t<FloatP>;
        using Point2fP = Point<FloatP, 2>;

        if constexpr (dr::is_jit_v<FloatP>) {
            return intersect_tree_jit<FloatP>(ray, active, any_hit);
        } else if constexpr (dr::is_array_v<FloatP>) {
            // An Embree packet: its live rays one after another
            constexpr size_t N = dr::size_v<FloatP>;
            VECSURF_COUNT(packets);
            alignas(64) float in[7][N], out[3][N];
            for (int a = 0; a < 3; ++a) {
                dr::store_aligned(in[a], ray.o[a]);
                dr::store_aligned(in[3 + a], ray.d[a]);
            }
            dr::store_aligned(in[6], ray.maxt);
            alignas(64) uint32_t live[N], found[N];
            dr::store_aligned(live, dr::select(active, UInt32P(1), UInt32P(0)));
            vecsurf::OriginLanes *lanes = m_spawn_origins ? &origin_lanes() : nullptr;
            for (size_t i = 0; i < N; ++i) {
                found[i] = 0;
                out[0][i] = dr::Infinity<float>;
                out[1][i] = out[2][i] = 0.f;
                if (!live[i]) continue;
                vecsurf::RayD r;
                r.o = vecsurf::Vec3(in[0][i], in[1][i], in[2][i]);
                r.d = vecsurf::Vec3(in[3][i], in[4][i], in[5][i]);
                r.maxt = in[6][i];
                float uv[2];
                if (trace(r, any_hit, out[0][i], uv, lanes, i)) {
                    found[i] = 1;
                    out[1][i] = uv[0];
                    out[2][i] = uv[1];
                }
            }
            MaskP hit = dr::load_aligned<UInt32P>(found) != 0u;
            return { hit, dr::load_aligned<FloatP>(out[0]),
                     Point2fP(dr::load_aligned<FloatP>(out[1]), dr::load_aligned<FloatP>(out[2])),
                     UInt32P((uint32_t) -1), UInt32P(0u) };
        } else {
            float t, uv[2];
            if (!active || !trace(to_double(ray), any_hit, t, uv, m_spawn_origins ? &origin_lanes() : nullptr))
                return { false, dr::Infinity<FloatP>, Point2fP(0.f), (uint32_t) -1, 0 };
            return { true, (FloatP) t, Point2fP(uv[0], uv[1]), (uint32_t) -1, 0u };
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
        if (!m_is_instance && recursion_depth > 0)
            return dr::zeros<SurfaceInteraction3f>();

        // prim_uv carries the surface and its (u, v) (hit_encoding.h), or the
        // shape's uv for the point of a silhouette sample (silhouette.h)
        UInt32 surface;
        Float su, sv;
        m_encoding->decode(pi.prim_uv.x(), pi.prim_uv.y(), surface, su, sv);
        ParameterPoint q = m_interaction.point(surface, su, sv, active);
        Mask uv_form = (pi.prim_index & Silhouettes::UVPrimIndex) != 0u;
        if (dr::any_or<true>(uv_form)) {
            ParameterPoint p = m_interaction.from_uv(pi.prim_uv, active);
            q.u = dr::select(uv_form, p.u, q.u);
            q.v = dr::select(uv_form, p.v, q.v);
            q.surface = dr::select(uv_form, p.surface, q.surface);
            q.R = m_interaction.ranges_of(q.surface, active);
        }
        return m_interaction.hit(ray, pi.t, q, ray_flags, theta(), m_options, this, active);
    }

    /// The motion of the point of fixed uv with the shape's parameters (the
    /// value stays si.p).
    Point3f differential_motion(const SurfaceInteraction3f &si, Mask active) const override {
        MI_MASK_ARGUMENT(active);
        if constexpr (!dr::is_diff_v<Float>)
            return si.p;
        else
            return m_interaction.motion(si.uv, si.p, theta(), active);
    }

    /// The point of the figure at `uv` in the same coordinates as `si.uv`:
    /// for a figure of N surfaces, u in [k/N, (k+1)/N] is surface k.
    SurfaceInteraction3f eval_parameterization(const Point2f &uv, uint32_t ray_flags,
                                               Mask active) const override {
        MI_MASK_ARGUMENT(active);
        ParameterPoint q = m_interaction.from_uv(uv, active);
        active &= dr::all((uv >= 0.f) && (uv <= 1.f));
        SurfaceInteraction3f si = m_interaction.at(q, ray_flags, theta(), m_options, this, active);
        si.t = dr::select(active, Float(0.f), dr::Infinity<Float>);
        PreliminaryIntersection3f pi = dr::zeros<PreliminaryIntersection3f>();
        pi.shape = this;
        Ray3f ray(si.p + si.n, -si.n, 0.f, Wavelength(0.f));
        si.finalize_surface_interaction(pi, ray, ray_flags, active);
        return si;
    }

    //! @}
    // =============================================================

    std::string figure_string() const {
        std::ostringstream oss;
        const auto &S = m_figure.surfaces;
        if (m_figure.is_part()) {
            std::map<std::string, size_t> types;
            size_t patches = 0;
            for (const auto &f : m_figure.faces) ++types[f.type];
            for (const auto &s : S) patches += s.is_patch;
            oss << "  filename = \"" << m_figure.filename << "\"," << std::endl
                << "  faces = " << m_figure.faces.size() << " (";
            bool first = true;
            for (const auto &[t, n] : types) { oss << (first ? "" : ", ") << n << " " << t; first = false; }
            oss << ")," << std::endl
                << "  surfaces = " << S.size() << " (" << patches << " rational Bezier patches, "
                << S.size() - patches << " expressions)," << std::endl
                << "  colors = " << m_figure.colors.size() << "," << std::endl;
            return oss.str();
        }
        if (m_interaction.is_patches()) {
            oss << "  filename = \"" << m_figure.filename << "\"," << std::endl
                << "  surfaces = " << S.size() << " Bezier patches (degree "
                << m_interaction.degree_u() << " x " << m_interaction.degree_v() << " at most)," << std::endl;
            return oss.str();
        }
        if (S.size() > 1) oss << "  surfaces = " << S.size() << "," << std::endl;
        for (size_t k = 0; k < S.size(); ++k) {
            std::string sfx = k == 0 ? "" : std::to_string(k);
            const auto &e = m_figure.expr[k];
            oss << "  x" << sfx << " = \"" << e[0] << "\"," << std::endl
                << "  y" << sfx << " = \"" << e[1] << "\"," << std::endl
                << "  z" << sfx << " = \"" << e[2] << "\"," << std::endl
                << "  u" << sfx << " = [" << S[k].u_min << ", " << S[k].u_max << "]"
                << (S[k].wrap_u ? " (wraps)" : "") << "," << std::endl
                << "  v" << sfx << " = [" << S[k].v_min << ", " << S[k].v_max << "]"
                << (S[k].wrap_v ? " (wraps)" : "") << "," << std::endl;
        }
        return oss.str();
    }

    std::string to_string() const override {
        const auto &s = tree().stats;
        std::ostringstream oss;
        oss << "VectorSurface[" << std::endl
            << figure_string()
            << "  formula = " << m_formula << "," << std::endl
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
            << "  samples = " << s.samples;
        if (s.surfaces > 1)
            oss << " (" << s.surfaces << " grids, one per surface)," << std::endl;
        else
            oss << " (" << s.samples_u << " x " << s.samples_v << ")," << std::endl;
        oss
            << "  dp = " << s.dp << "," << std::endl
            << "  depth = " << s.depth << " (max_depth = " << m_params.max_depth << "),"
            << std::endl
            << "  nodes = " << s.nodes << "," << std::endl
            << "  leaves = " << s.leaves << "," << std::endl
            << "  surface_leaves = " << s.surface_leaves << "," << std::endl
            << "  neighbor_leaves = " << s.neighbor_leaves << "," << std::endl
            << "  max_depth_leaves = " << s.max_depth_leaves << "," << std::endl
            << "  domains = " << tree().domains.size() << "," << std::endl
            << "  pieces = " << s.pieces << "," << std::endl
            << "  convex_caps = " << s.caps << " (holding " << s.capped_pieces << " pieces)," << std::endl
            << "  builds = " << m_builds << "," << std::endl
            << "  tree_source = \"" << (m_tree_built ? "built" : "shared") << "\"," << std::endl
            << "  build_time = " << s.build_seconds << " s (step " << s.stage_seconds[0]
            << ", sampling " << s.stage_seconds[1] << ", extrema " << s.stage_seconds[2]
            << ", octree " << s.stage_seconds[3] << ", pieces " << s.stage_seconds[4]
            << ", neighbours " << s.stage_seconds[5] << ", convex caps " << s.stage_seconds[6] << "),"
            << std::endl
            << "  tree_memory = " << s.memory_bytes + m_shared->traversal->memory_bytes()
            << " bytes (walk " << m_shared->traversal->memory_bytes() << ")," << std::endl
            << "  tree_shared_by = " << vecsurf::shapes_holding(m_shared) << "," << std::endl
            << "  inside_proof = " << inside_proof_string() << "," << std::endl
            << "  support_proof = " << support_proof_string() << "," << std::endl
            << "  surface_area = " << m_surface_area << "," << std::endl
            << "  area_sampling = "
            << (!this->is_emitter() ? std::string("none (not an emitter)")
                                    : "table of " + std::to_string(m_area_sampler.size()) +
                                           (m_area_cells.trimmed ? " pieces of trimmed parameter cells"
                                                                 : " parameter cells"))
            << "," << std::endl
            << "  silhouettes = "
            << (m_silhouettes.trimmed() ? std::string("none (not yet for trimmed faces)")
                                        : "interior" + (m_silhouettes.piece_count()
                    ? ", perimeter (" + std::to_string(m_silhouettes.piece_count()) + " edge pieces)"
                    : std::string()))
            << "," << std::endl
#if defined(VECSURF_COUNTERS)
            << "  counters = packets " << vecsurf::counters.packets << " lanes "
            << vecsurf::counters.lanes << " domains " << vecsurf::counters.domains
            << " nodes " << vecsurf::counters.nodes
            << " pieces " << vecsurf::counters.pieces << " newton " << vecsurf::counters.newton
            << " evals " << vecsurf::counters.evals << " hits " << vecsurf::counters.hits
            << " fails " << vecsurf::counters.fails << " beyond " << vecsurf::counters.beyond
            << " outside " << vecsurf::counters.outside
            << " excluded " << vecsurf::counters.excluded << " searches "
            << vecsurf::counters.searches << " boxes " << vecsurf::counters.boxes << " tiny "
            << vecsurf::counters.tiny << " overflow " << vecsurf::counters.overflow
            << " cap_passed " << vecsurf::counters.cap_passed
            << " origin_known " << vecsurf::counters.origin_known
            << "," << std::endl
#endif
            << "  to_world = " << string::indent(m_to_world, 13) << "," << std::endl
            << "  " << string::indent(get_children_string()) << std::endl
            << "]";
        return oss.str();
    }

    MI_DECLARE_CLASS(VectorSurface)

private:
    /// The source of gamma and min_distance, and the figure's world bounds (what
    /// the package's loader measures viewing distances to).
    /// What the parity proof of shadow rays from inside covers (inside_proof.h).
    std::string inside_proof_string() const {
        const vecsurf::InsideProof &ip = m_shared->traversal->inside_proof();
        if (!ip.active()) return "none (not one closed untrimmed surface, or no cell proved)";
        std::ostringstream o;
        o << ip.proved_cells() << " of " << vecsurf::InsideProof::Cells * vecsurf::InsideProof::Cells
          << " parameter cells (" << ip.build_seconds() << " s)";
        return o.str();
    }

    /// What the supporting planes of rays leaving the hull cover (support_proof.h).
    std::string support_proof_string() const {
        const vecsurf::SupportProof &sp = m_shared->traversal->support_proof();
        if (!sp.active()) return "none (no cell whose tangent planes the whole figure keeps to one side of)";
        std::ostringstream o;
        o << sp.proved_cells() << " of " << sp.cells() << " parameter cells, " << std::setprecision(4)
          << 100.0 * sp.proved_area() << "% of the area (" << std::setprecision(3) << sp.build_seconds() << " s)";
        return o.str();
    }

    std::string accuracy_string() const {
        std::ostringstream oss;
        if (!m_accuracy_source.empty())
            oss << "  accuracy_source = \"" << m_accuracy_source << "\"," << std::endl;
        vecsurf::Vec3 lo, hi;
        if (vecsurf::figure_bounds(m_figure.surfaces, lo, hi))
            oss << "  surface_bounds = [" << lo.x << ", " << lo.y << ", " << lo.z << "] - ["
                << hi.x << ", " << hi.y << ", " << hi.z << "]," << std::endl;
        return oss.str();
    }

    //! @}
    // =============================================================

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
    intersect_tree_jit(const Ray3fP &ray, dr::mask_t<FloatP> active, bool any_hit) const {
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
        std::vector<uint32_t> valid(n, 0);
        auto work = [&](size_t b, size_t e) {
            for (size_t i = b; i < e; ++i) {
                if (!act[i]) continue;
                vecsurf::RayD r;
                r.o = vecsurf::Vec3(c[0][i], c[1][i], c[2][i]);
                r.d = vecsurf::Vec3(c[3][i], c[4][i], c[5][i]);
                r.maxt = maxt[i];
                float uv[2];
                if (!trace(r, any_hit, t[i], uv)) continue;
                u[i] = uv[0];
                v[i] = uv[1];
                valid[i] = 1;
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
        return { vv != 0u, tt, uv, UInt32P((uint32_t) -1), UInt32P(0u) };
    }

    Figure m_figure;
    vecsurf::TreeParameters m_params;
    /// The classification tree, shared by the shapes of the same definition
    /// and settings; it stands at to_world less m_offset (its translation).
    std::shared_ptr<const vecsurf::SharedTree> m_shared;
    vecsurf::Vec3 m_offset;
    std::unique_ptr<vecsurf::HitEncoding> m_encoding;
    double m_surface_area = 0;
    DynamicBuffer<Float> m_face_rgb, m_face_coeff;  ///< a part's face colours, per surface
    vecsurf::AreaCells m_area_cells;
    AreaSampler<Float, Spectrum> m_area_sampler;  ///< the parameter cells by area
    SolidAngleSampler<Float, Spectrum> m_solid_angle;  ///< an emitter's cells by solid angle
    bool m_sample_solid_angle = true;  ///< emitter_sampling
    Silhouettes m_silhouettes;  ///< what the projective integrators sample
    double m_min_distance_used = 0;
    bool m_explicit_min_distance = false;
    std::string m_accuracy_source;  ///< where gamma and min_distance came from
    FigureInteraction<Float, Spectrum> m_interaction;  ///< the interaction at (u, v)
    std::vector<Float> m_constants;  ///< the named constants, as mi.traverse shows them
    ScalarAffineTransform4f m_built_to_world;  ///< the to_world the tree was built for
    size_t m_builds = 0;  ///< trees built (str(shape): a BSDF edit does not rebuild)
    bool m_tree_built = false;  ///< the last tree built for this shape, not shared
    vecsurf::Box m_surface_bounds;  ///< what bbox() reports
    typename FigureInteraction<Float, Spectrum>::Options m_options;
    bool m_traversal_only = false;  ///< every domain reports no hit (benchmarks)
    bool m_spawn_origins = true;    ///< lanes keep their last hit (OriginLanes)
    bool m_support_proof = true;    ///< supporting planes answer rays leaving the hull
    std::string m_formula;          ///< how F is evaluated: compiled, or why interpreted

    MI_TRAVERSE_CB(Base)
};

MI_EXPORT_PLUGIN(VectorSurface)
NAMESPACE_END(mitsuba)

/// The formulas' sine and cosine (vecsurf::sincos_fma, which the compiled
/// formula spells the same) for tests/test_compiled_formula.py, through ctypes.
extern "C" __attribute__((visibility("default"))) void vecsurf_sincos(double x, double *s, double *c) {
    vecsurf::sincos_fma(x, *s, *c);
}
