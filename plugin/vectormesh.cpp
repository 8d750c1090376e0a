#include <mitsuba/core/fwd.h>
#include <mitsuba/core/properties.h>
#include <mitsuba/core/transform.h>
#include <mitsuba/render/fwd.h>
#include <mitsuba/render/mesh.h>

#include "surfaces/surface_properties.h"

NAMESPACE_BEGIN(mitsuba)

/**!

.. _shape-vectormesh:

Tessellated vector-defined surface (:monosp:`vectormesh`)
---------------------------------------------------------

The surface of a :ref:`vectorsurface <shape-vectorsurface>` as a triangle mesh: the same
parameters read by the same code (so swapping ``type="vectorsurface"`` for
``type="vectormesh"`` in a scene is all it takes), plus the tessellation. It is a real
Mitsuba ``Mesh``: a reference for image comparisons, and a mesh to export
(``python -m vecsurf tessellate``).

.. pluginparameters::

 * - x, y, z, u_min, u_max, v_min, v_max, (named constants), x1, y1, ..., filename,
     flip_normals, to_world
   - (as vectorsurface)
   - The surface or figure (several expression surfaces, or the Bezier patches of a
     file), exactly as for ``vectorsurface``; each surface gets its own grid. Its tree
     parameters (``gamma``,
     ``min_distance``, ``max_depth``, ``neighbors``, ``split``, ``max_normal_angle``,
     ``max_samples``, ``accuracy_source``, ``compute_all``) are accepted and ignored.

 * - u_res, v_res
   - |int|
   - Number of grid cells along u and v of each surface (each cell is two triangles).
     When both are given they win over ``chord_error``.

 * - chord_error
   - |float|
   - Target distance between the mesh and the surface, in world units. The cells are
     chosen so that (|F_uu| + |F_uv|) du^2 / 8 and (|F_vv| + |F_uv|) dv^2 / 8 stay below
     half of it each, with the second derivatives' maxima taken on a 65 x 65 grid
     (17 x 17 per Bezier patch). (Default: 0.001 times the figure's bounding-box
     diagonal)

 * - max_triangles
   - |int|
   - Refuse a tessellation with more triangles than this. (Default: 33554432)

Vertices carry the exact position F(u, v), the exact normal F_u x F_v normalized (at a
pole or an apex, where it vanishes, the normal a hair inside the parameter domain, never
NaN), and the texture coordinate ((u - u_min)/(u_max - u_min), (v - v_min)/(v_max -
v_min)), as the hits of ``vectorsurface`` do (for a figure of N surfaces, surface k's
u coordinate is mapped into [k/N, (k+1)/N]). Where a parameter wraps around (a torus,
the longitude of a sphere) the seam's vertices repeat the first column's positions bit
for bit, so the mesh is closed there while the texture coordinates run from 0 to 1.
Triangles of zero area (on a row of parameters that maps to one point) are left out.
 */

template <typename Float, typename Spectrum>
class VectorMesh final : public Mesh<Float, Spectrum> {
public:
    MI_IMPORT_BASE(Mesh, m_name, m_bbox, m_to_world, m_vertex_count, m_face_count,
                   m_vertex_positions, m_vertex_normals, m_vertex_texcoords, m_faces,
                   initialize)
    MI_IMPORT_TYPES()

    using typename Base::ScalarSize;
    using typename Base::ScalarIndex;
    using typename Base::FloatStorage;

    VectorMesh(const Properties &props) : Base(props) {
        Figure fig = read_figure(props, "vectormesh");
        if (fig.is_part())
            Throw("vectormesh: parameter 'filename': \"%s\" is a CAD part, whose faces are "
                  "trimmed; vectormesh tessellates whole parameter rectangles only. Render it "
                  "with vectorsurface, or mesh the STEP file with Open CASCADE "
                  "(vecsurf.cad_parts.reference_mesh)", fig.filename);
        for (auto &s : fig.surfaces) {
            set_to_world(s, m_to_world.scalar());
            s.detect_edges();
        }
        // vectorsurface's tree parameters: accepted, so that a scene can swap types
        for (const char *name : { "gamma", "min_distance", "max_depth", "neighbors", "split",
                                  "max_normal_angle", "max_samples", "accuracy_source",
                                  "compute_all" })
            props.mark_queried(name);
        bool flip = props.get<bool>("flip_normals", false);
        m_name = props.id().empty() ? std::string("vectormesh") : std::string(props.id());

        double diag = figure_diagonal(fig);
        int64_t max_tris = props.get<int64_t>("max_triangles", 1ll << 25);
        std::vector<std::pair<uint32_t, uint32_t>> cells;
        double triangles = 0;
        for (const auto &s : fig.surfaces) {
            cells.push_back(resolution(props, s, 1e-3 * diag));
            triangles += 2.0 * cells.back().first * cells.back().second;
        }
        if (triangles > (double) max_tris)
            Throw("vectormesh: the tessellation needs %.0f triangles, more than max_triangles "
                  "= %d. Increase 'chord_error' or lower 'u_res'/'v_res'", triangles, max_tris);
        Buffers buf;
        for (size_t k = 0; k < fig.surfaces.size(); ++k)
            tessellate(fig.surfaces[k], cells[k].first, cells[k].second, flip, k,
                       fig.surfaces.size(), buf);
        upload(buf);
        m_cells_u = cells[0].first;
        m_cells_v = cells[0].second;
        m_surfaces = fig.surfaces.size();
        initialize();
    }

    // =============================================================
    //! @{ \name Tessellation
    // =============================================================

    static double figure_diagonal(const Figure &fig) {
        vecsurf::Vec3 lo, hi;
        if (!vecsurf::figure_bounds(fig.surfaces, lo, hi))
            Throw("vectormesh: the surface is not finite everywhere on its parameter "
                  "ranges: an expression is undefined there. Restrict "
                  "u_min/u_max/v_min/v_max");
        return vecsurf::norm(hi - lo);
    }

    /// Cells along u and v of one surface: given, or from the target chord error
    /// (default: 1e-3 of the figure's bounding box diagonal).
    static std::pair<uint32_t, uint32_t> resolution(const Properties &props,
                                                     const vecsurf::Surface &s,
                                                     double default_eps) {
        int64_t ures = props.get<int64_t>("u_res", 0), vres = props.get<int64_t>("v_res", 0);
        if (props.has_property("u_res") != props.has_property("v_res"))
            Throw("vectormesh: give both 'u_res' and 'v_res', or neither (then "
                  "'chord_error' sets them)");
        double nu, nv;
        if (props.has_property("u_res")) {
            if (ures < 1 || vres < 1)
                Throw("vectormesh: 'u_res' and 'v_res' must be at least 1 (they are %d, %d)",
                      ures, vres);
            nu = (double) ures;
            nv = (double) vres;
        } else {
            const int G = s.is_patch ? 17 : 65;
            double muu = 0, muv = 0, mvv = 0;
            for (int i = 0; i < G; ++i)
                for (int j = 0; j < G; ++j) {
                    vecsurf::SurfacePoint2 p =
                        s.eval2(s.u_min + (s.u_max - s.u_min) * i / (G - 1),
                                s.v_min + (s.v_max - s.v_min) * j / (G - 1));
                    muu = std::max(muu, vecsurf::norm(p.fuu));
                    muv = std::max(muv, vecsurf::norm(p.fuv));
                    mvv = std::max(mvv, vecsurf::norm(p.fvv));
                }
            double eps = props.get<double>("chord_error", default_eps);
            if (!(eps > 0) || !std::isfinite(eps))
                Throw("vectormesh: 'chord_error' must be a finite number > 0 (it is %f)", eps);
            auto cells = [&](double range, double m) {
                // each direction gets half of the budget: at a triangle's
                // centre the two deviations add up
                return m > 0 ? std::ceil(range / std::sqrt(4.0 * eps / m)) : 1.0;
            };
            nu = cells(s.u_max - s.u_min, muu + muv);
            nv = cells(s.v_max - s.v_min, mvv + muv);
        }
        // A wrapped parameter needs 3 cells at least to enclose anything
        nu = std::max(nu, s.wrap_u ? 3.0 : 1.0);
        nv = std::max(nv, s.wrap_v ? 3.0 : 1.0);
        if (nu * nv > 1e12) nu = nv = 1e6;  // refused by max_triangles
        return { (uint32_t) nu, (uint32_t) nv };
    }

    struct Buffers {
        std::vector<float> pos, nrm, uv;
        std::vector<uint32_t> faces;
    };

    /// Append surface `index` of `count` as (nu + 1) x (nv + 1) vertices; uv as
    /// vectorsurface's (the figure's surfaces side by side along u).
    void tessellate(const vecsurf::Surface &s, uint32_t nu, uint32_t nv, bool flip,
                    size_t index, size_t count, Buffers &buf) {
        uint32_t cu = nu + 1, cv = nv + 1;
        size_t nvert = (size_t) cu * cv, base = buf.pos.size() / 3;
        buf.pos.resize(3 * (base + nvert));
        buf.nrm.resize(3 * (base + nvert));
        buf.uv.resize(2 * (base + nvert));
        float *pos = buf.pos.data() + 3 * base, *nrm = buf.nrm.data() + 3 * base,
              *uv = buf.uv.data() + 2 * base;
        for (uint32_t i = 0; i < cu; ++i)
            for (uint32_t j = 0; j < cv; ++j) {
                // The seam repeats the first row/column exactly (a closed mesh)
                uint32_t ie = (s.wrap_u && i == nu) ? 0 : i, je = (s.wrap_v && j == nv) ? 0 : j;
                double u = s.u_min + (s.u_max - s.u_min) * ie / nu,
                       v = s.v_min + (s.v_max - s.v_min) * je / nv;
                vecsurf::SurfacePoint p = s.eval(u, v);
                vecsurf::Vec3 n = s.normal(u, v);
                if (flip) n = n * -1.0;
                size_t k = (size_t) i * cv + j;
                for (int a = 0; a < 3; ++a) {
                    pos[3 * k + a] = (float) p.p[a];
                    nrm[3 * k + a] = (float) n[a];
                }
                uv[2 * k] = (float) ((index + (double) i / nu) / count);
                uv[2 * k + 1] = (float) j / nv;
                if (!std::isfinite(pos[3 * k] + pos[3 * k + 1] + pos[3 * k + 2]))
                    Throw("vectormesh: the surface is not finite at u = %f, v = %f: an "
                          "expression is undefined there. Restrict u_min/u_max/v_min/v_max",
                          u, v);
                m_bbox.expand(ScalarPoint3f(pos[3 * k], pos[3 * k + 1], pos[3 * k + 2]));
            }

        std::vector<uint32_t> &faces = buf.faces;
        auto at = [&](uint32_t k) {
            return vecsurf::Vec3(pos[3 * k], pos[3 * k + 1], pos[3 * k + 2]);
        };
        auto add = [&](uint32_t a, uint32_t b, uint32_t c) {
            // Zero-area triangles (two corners on one pole, to rounding) are left out
            vecsurf::Vec3 e1 = at(b) - at(a), e2 = at(c) - at(a);
            double longest = std::max({ vecsurf::dot(e1, e1), vecsurf::dot(e2, e2),
                                        vecsurf::dot(e2 - e1, e2 - e1) });
            if (vecsurf::norm(vecsurf::cross(e1, e2)) <= 1e-7 * longest) return;
            if (flip) std::swap(b, c);
            faces.insert(faces.end(), { (uint32_t) (base + a), (uint32_t) (base + b),
                                        (uint32_t) (base + c) });
        };
        for (uint32_t i = 0; i < nu; ++i)
            for (uint32_t j = 0; j < nv; ++j) {
                uint32_t a = i * cv + j, b = (i + 1) * cv + j, c = (i + 1) * cv + j + 1,
                         d = i * cv + j + 1;
                // (a, b, c) winds like F_u x F_v
                add(a, b, c);
                add(a, c, d);
            }

    }

    void upload(const Buffers &buf) {
        m_vertex_count = (ScalarSize) (buf.pos.size() / 3);
        m_face_count = (ScalarSize) (buf.faces.size() / 3);
        m_faces = dr::load<DynamicBuffer<UInt32>>(buf.faces.data(), buf.faces.size());
        m_vertex_positions = dr::load<FloatStorage>(buf.pos.data(), buf.pos.size());
        m_vertex_normals = dr::load<FloatStorage>(buf.nrm.data(), buf.nrm.size());
        m_vertex_texcoords = dr::load<FloatStorage>(buf.uv.data(), buf.uv.size());
    }

    //! @}
    // =============================================================

    std::string to_string() const override {
        std::ostringstream oss;
        oss << "VectorMesh[" << std::endl
            << "  name = \"" << m_name << "\"," << std::endl
            << "  surfaces = " << m_surfaces << "," << std::endl
            << "  cells = " << m_cells_u << " x " << m_cells_v
            << (m_surfaces > 1 ? " (of the first surface)" : "") << "," << std::endl
            << "  vertex_count = " << m_vertex_count << "," << std::endl
            << "  face_count = " << m_face_count << "," << std::endl
            << "  bbox = " << string::indent(m_bbox) << std::endl
            << "]";
        return oss.str();
    }

    MI_DECLARE_CLASS(VectorMesh)

private:
    uint32_t m_cells_u = 0, m_cells_v = 0;
    size_t m_surfaces = 1;

    MI_TRAVERSE_CB(Base)
};

MI_EXPORT_PLUGIN(VectorMesh)
NAMESPACE_END(mitsuba)
