/*
    area_sampling.h -- the surface's area over a grid of parameter cells.

    One table serves the shape's surface_area(), sampling positions by area
    when the shape is an area emitter, and sampling the points of interior
    silhouettes (silhouette.h): cell (i, j) of each surface of the figure
    gets the area of F over it (4-point Gauss-Legendre of |F_u x F_v|), a
    cell is picked with probability proportional to that area (AreaSampler),
    and (u, v) is uniform inside it. The density by area at F(u, v) in cell
    (i, j) is then
        p = (A_ij / A) / (du dv |F_u x F_v|(u, v)).
    The cell is picked in two steps, its row i (a surface's cells along v
    at one u) by the first sample and its column j within the row by the
    second, so that the map from [0, 1]^2 is continuous along each row and
    a cell is a rectangle of the square, as warp::square_to_uniform_sphere
    is on Mitsuba's sphere. One pick along all cells in a row cut the
    square into slivers 1/(C^2) wide: the octree guiding of the projective
    integrators, which estimates each leaf's mass from uniform samples and
    drops a leaf that saw none, lost most of a small light's shadow there
    (docs/differentiable.md).

    On a trimmed face (a CAD part) a cell counts only its part inside the
    trim. A cell the trim's edges cross is cut, exactly, into convex pieces
    of its region (quadrants, halves of a quadrant by one edge, wedges at a
    loop's vertex) and those into triangles: the entries sampled, each with
    probability in proportion to its (u, v) area, so that the density stays
    uniform over the cell's region, (A_ij / A) / (a_ij |F_u x F_v|) with a_ij
    the region's (u, v) area, and pdf_position still reads it by the cell.
*/

#pragma once

#include <mitsuba/core/distr_1d.h>

#include "trace/figure_interaction.h"
#include "surfaces/surface.h"

#include <vector>

namespace vecsurf {

/// A convex part of a cell's region, uniform in (u, v): the parallelogram
/// a + s e1 + t e2 (s, t in [0, 1]), or its half s + t <= 1.
struct AreaEntry {
    uint32_t surface = 0, cell = 0;  ///< cell: its index in AreaCells::area
    double a[2], e1[2], e2[2];
    bool triangle = false;
    double uv_area() const {
        double c = std::abs(e1[0] * e2[1] - e1[1] * e2[0]);
        return triangle ? 0.5 * c : c;
    }
};

struct AreaCells {
    int per_side = 64;         ///< cells per parameter of each surface
    std::vector<double> area;  ///< surface k's cell (i, j) at (k C + i) C + j, i along u
    double total = 0;
    /// A figure with trims: the entries of every cell's region, each cell's
    /// (u, v) area inside the trim, and the cells whose region was taken
    /// whole or not at all below the decomposition's depth (none expected)
    bool trimmed = false;
    std::vector<AreaEntry> entries;
    std::vector<double> uv_area;
    std::vector<double> cell_uv_size;  ///< per surface: its whole (u, v) rectangle's area
    size_t approximated = 0;
};

/// |F_u x F_v| integrated over an entry (4 x 4 Gauss-Legendre; a triangle
/// through the collapsed square s, t (1 - s), whose Jacobian is 1 - s).
inline double entry_area(const Surface &s, const AreaEntry &e) {
    const double *x = GaussLegendreX, *w = GaussLegendreW;
    double det = std::abs(e.e1[0] * e.e2[1] - e.e1[1] * e.e2[0]), a = 0;
    for (int p = 0; p < 4; ++p)
        for (int q = 0; q < 4; ++q) {
            double ss = 0.5 + 0.5 * x[p], t = 0.5 + 0.5 * x[q], jac = 1.0;
            if (e.triangle) { jac = 1.0 - ss; t *= 1.0 - ss; }
            SurfacePoint sp = s.eval(e.a[0] + ss * e.e1[0] + t * e.e2[0], e.a[1] + ss * e.e1[1] + t * e.e2[1]);
            a += w[p] * w[q] * jac * norm(cross(sp.fu, sp.fv));
        }
    return a * det * 0.25;
}

/// Cuts a cell of a trimmed surface into entries (see the top).
class TrimmedCell {
public:
    static constexpr int MaxDepth = 10;  ///< quadrant levels below the cell

    TrimmedCell(const Surface &s, uint32_t surface, uint32_t cell, std::vector<AreaEntry> &out)
        : m_s(s), m_t(*s.trim), m_surface(surface), m_cell(cell), m_out(out) { }

    /// Returns false where a part below MaxDepth had to be taken by its centre.
    bool cut(double u0, double u1, double v0, double v1, int depth = 0) {
        Trim::Class c = m_s.trim_class(u0, u1, v0, v1);
        if (c == Trim::Outside) return true;
        if (c == Trim::Inside) { rect(u0, u1, v0, v1); return true; }
        // In the face's parameters, where the loops are
        double a0 = fu(u0), a1 = fu(u1), b0 = fv(v0), b1 = fv(v1);
        if (a0 > a1) std::swap(a0, a1);
        if (b0 > b1) std::swap(b0, b1);
        uint32_t e[3];
        int n = m_t.edges_meeting(a0, a1, b0, b1, e, 2);
        std::vector<double> box = { a0, b0, a1, b0, a1, b1, a0, b1 };
        if (n == 1) {  // one edge across: the half of the box on its inner side
            double A[2], B[2];
            m_t.edge_points(e[0], A, B);
            double nx = -(B[1] - A[1]), ny = B[0] - A[0], best = -1, side = 1;
            for (int k = 0; k < 4; ++k) {  // the corner farthest from the line tells
                double d = nx * (box[2 * k] - A[0]) + ny * (box[2 * k + 1] - A[1]);
                if (std::abs(d) > best) {
                    best = std::abs(d);
                    side = (m_t.parity(box[2 * k], box[2 * k + 1]) ? 1.0 : -1.0) * (d > 0 ? 1.0 : -1.0);
                }
            }
            clip(box, A, nx * side, ny * side);
            convex(box);
            return true;
        }
        if (n == 2) {
            uint32_t p = e[0], q = e[1];
            if (m_t.next_edge(q) == p) std::swap(p, q);  // p ends where q begins
            if (m_t.next_edge(p) == q) {
                double P[2], V[2], W[2], Q[2];
                m_t.edge_points(p, P, V);
                m_t.edge_points(q, W, Q);
                if (V[0] >= a0 && V[0] <= a1 && V[1] >= b0 && V[1] <= b1) {
                    wedge(box, P, V, Q, std::min({ a1 - a0, b1 - b0 }));
                    return true;
                }
            }
        }
        if (depth < MaxDepth) {
            double um = 0.5 * (u0 + u1), vm = 0.5 * (v0 + v1);
            bool exact = cut(u0, um, v0, vm, depth + 1);
            exact &= cut(um, u1, v0, vm, depth + 1);
            exact &= cut(u0, um, vm, v1, depth + 1);
            exact &= cut(um, u1, vm, v1, depth + 1);
            return exact;
        }
        if (m_t.parity(0.5 * (a0 + a1), 0.5 * (b0 + b1))) rect(u0, u1, v0, v1);
        return false;
    }

private:
    double fu(double u) const { return m_s.face_u0 + m_s.face_su * u; }
    double fv(double v) const { return m_s.face_v0 + m_s.face_sv * v; }

    void rect(double u0, double u1, double v0, double v1) {
        AreaEntry e;
        e.surface = m_surface; e.cell = m_cell;
        e.a[0] = u0; e.a[1] = v0;
        e.e1[0] = u1 - u0; e.e1[1] = 0;
        e.e2[0] = 0; e.e2[1] = v1 - v0;
        m_out.push_back(e);
    }

    /// Keep the part of the convex polygon where n . (x - A) >= 0.
    static void clip(std::vector<double> &poly, const double A[2], double nx, double ny) {
        std::vector<double> out;
        size_t n = poly.size() / 2;
        auto d = [&](size_t i) { return nx * (poly[2 * i] - A[0]) + ny * (poly[2 * i + 1] - A[1]); };
        for (size_t i = 0; i < n; ++i) {
            size_t j = (i + 1) % n;
            double di = d(i), dj = d(j);
            if (di >= 0) { out.push_back(poly[2 * i]); out.push_back(poly[2 * i + 1]); }
            if ((di >= 0) != (dj >= 0)) {
                double s = di / (di - dj);
                out.push_back(poly[2 * i] + s * (poly[2 * j] - poly[2 * i]));
                out.push_back(poly[2 * i + 1] + s * (poly[2 * j + 1] - poly[2 * i + 1]));
            }
        }
        poly.swap(out);
    }

    /// The region near a loop's vertex V between its edges from P and to Q:
    /// the convex wedge the two lines bound, or the box less that wedge.
    void wedge(const std::vector<double> &box, const double P[2], const double V[2], const double Q[2], double size) {
        double p[2] = { P[0] - V[0], P[1] - V[1] }, q[2] = { Q[0] - V[0], Q[1] - V[1] };
        double lp = std::hypot(p[0], p[1]), lq = std::hypot(q[0], q[1]);
        double cr = p[0] * q[1] - p[1] * q[0];
        if (std::abs(cr) <= 1e-12 * lp * lq) {
            // Straight on: one line, as for one edge across
            double nx = -(Q[1] - P[1]), ny = Q[0] - P[0];
            double h = 1e-3 * size / std::hypot(nx, ny);
            double side = m_t.parity(V[0] + nx * h, V[1] + ny * h) ? 1.0 : -1.0;
            std::vector<double> b = box;
            clip(b, V, nx * side, ny * side);
            convex(b);
            return;
        }
        // Normals of the lines V-P and V-Q pointing into the convex wedge
        double n1[2] = { -p[1], p[0] }, n2[2] = { -q[1], q[0] };
        if (n1[0] * q[0] + n1[1] * q[1] < 0) { n1[0] = -n1[0]; n1[1] = -n1[1]; }
        if (n2[0] * p[0] + n2[1] * p[1] < 0) { n2[0] = -n2[0]; n2[1] = -n2[1]; }
        // A point inside the convex wedge, near V, decides which side is in
        double h = 1e-3 * std::min({ size, lp, lq });
        double m[2] = { p[0] / lp + q[0] / lq, p[1] / lp + q[1] / lq }, lm = std::hypot(m[0], m[1]);
        double T[2] = { V[0] + h * m[0] / lm, V[1] + h * m[1] / lm };
        std::vector<double> a = box;
        if (m_t.parity(T[0], T[1])) {
            clip(a, V, n1[0], n1[1]);
            clip(a, V, n2[0], n2[1]);
            convex(a);
        } else {
            std::vector<double> b = box;
            clip(a, V, -n1[0], -n1[1]);               // beyond the first line
            clip(b, V, n1[0], n1[1]);                 // before it, beyond the second
            clip(b, V, -n2[0], -n2[1]);
            convex(a);
            convex(b);
        }
    }

    /// A convex polygon (face parameters) as a fan of triangles.
    void convex(const std::vector<double> &poly) {
        size_t n = poly.size() / 2;
        if (n < 3) return;
        auto to_s = [&](double x, double y, double out[2]) {
            out[0] = (x - m_s.face_u0) / m_s.face_su;
            out[1] = (y - m_s.face_v0) / m_s.face_sv;
        };
        double a[2];
        to_s(poly[0], poly[1], a);
        for (size_t k = 1; k + 1 < n; ++k) {
            double b[2], c[2];
            to_s(poly[2 * k], poly[2 * k + 1], b);
            to_s(poly[2 * k + 2], poly[2 * k + 3], c);
            AreaEntry e;
            e.surface = m_surface; e.cell = m_cell; e.triangle = true;
            e.a[0] = a[0]; e.a[1] = a[1];
            e.e1[0] = b[0] - a[0]; e.e1[1] = b[1] - a[1];
            e.e2[0] = c[0] - a[0]; e.e2[1] = c[1] - a[1];
            if (e.uv_area() > 0) m_out.push_back(e);
        }
    }

    const Surface &m_s;
    const Trim &m_t;
    uint32_t m_surface, m_cell;
    std::vector<AreaEntry> &m_out;
};

/// Areas of the C x C parameter cells of every surface of a figure.
inline AreaCells integrate_cell_areas(const std::vector<Surface> &surfaces, int C) {
    const double *x = GaussLegendreX, *w = GaussLegendreW;
    AreaCells cells;
    cells.per_side = C;
    cells.area.assign(surfaces.size() * C * C, 0.0);
    for (const Surface &s : surfaces) {
        cells.trimmed |= (bool) s.trim;
        cells.cell_uv_size.push_back((s.u_max - s.u_min) * (s.v_max - s.v_min));
    }
    if (cells.trimmed) cells.uv_area.assign(cells.area.size(), 0.0);
    for (size_t k = 0; k < surfaces.size(); ++k) {
        const Surface &s = surfaces[k];
        double du = (s.u_max - s.u_min) / C, dv = (s.v_max - s.v_min) / C;
        for (int i = 0; i < C; ++i)
            for (int j = 0; j < C; ++j) {
                const size_t index = (k * C + i) * C + j;
                if (cells.trimmed) {
                    // The cell's region inside the trim (the whole cell without one)
                    size_t first = cells.entries.size();
                    double u0 = s.u_min + du * i, v0 = s.v_min + dv * j;
                    if (s.trim) {
                        TrimmedCell cut(s, (uint32_t) k, (uint32_t) index, cells.entries);
                        if (!cut.cut(u0, u0 + du, v0, v0 + dv)) ++cells.approximated;
                    } else {
                        AreaEntry e;
                        e.surface = (uint32_t) k; e.cell = (uint32_t) index;
                        e.a[0] = u0; e.a[1] = v0; e.e1[0] = du; e.e1[1] = 0; e.e2[0] = 0; e.e2[1] = dv;
                        cells.entries.push_back(e);
                    }
                    double a = 0, uv = 0;
                    for (size_t q = first; q < cells.entries.size(); ++q) {
                        a += entry_area(s, cells.entries[q]);
                        uv += cells.entries[q].uv_area();
                    }
                    cells.area[index] = a;
                    cells.uv_area[index] = uv;
                    cells.total += a;
                    continue;
                }
                double a = 0;
                for (int p = 0; p < 4; ++p)
                    for (int q = 0; q < 4; ++q) {
                        double u = s.u_min + du * (i + 0.5 + 0.5 * x[p]),
                               v = s.v_min + dv * (j + 0.5 + 0.5 * x[q]);
                        SurfacePoint sp = s.eval(u, v);
                        a += w[p] * w[q] * norm(cross(sp.fu, sp.fv));
                    }
                a *= du * dv * 0.25;
                cells.area[index] = a;
                cells.total += a;
            }
    }
    return cells;
}

} // namespace vecsurf

NAMESPACE_BEGIN(mitsuba)

/// Density by area at F(u, v) (F_u, F_v there) of a point uniform in a cell of
/// probability `prob`, the parameter rectangle cut into C x C cells: the
/// probability spread over the cell's (u, v), divided by |F_u x F_v|. At a
/// pole the element vanishes: no finite density, and no sample lands there.
template <typename Float, typename Vector3f, typename ParameterPoint>
Float cell_density(const Float &prob, const ParameterPoint &q, const Vector3f &fu, const Vector3f &fv, int C) {
    Float jacobian = dr::norm(dr::cross(fu, fv)) * q.R.su * q.R.sv * (1.f / (float) (C * C));
    return dr::select(jacobian > 0.f, prob / jacobian, 0.f);
}

/// Parameter points sampled by area from the table of cells (see the top).
template <typename Float, typename Spectrum> class AreaSampler {
public:
    MI_IMPORT_TYPES()
    using Interaction = FigureInteraction<Float, Spectrum>;
    using ParameterPoint = typename Interaction::ParameterPoint;

    void build(const vecsurf::AreaCells &cells) {
        m_per_side = cells.per_side;
        m_trimmed = cells.trimmed;
        if (!m_trimmed) {
            std::vector<ScalarFloat> pmf(cells.area.begin(), cells.area.end());
            m_distr = DiscreteDistribution<Float>(pmf.data(), pmf.size());
            // The rows' masses and, per row, the cumulative share of its cells
            // (uniform in a row without area: it is never picked)
            const size_t C = (size_t) m_per_side, rows = cells.area.size() / C;
            std::vector<ScalarFloat> row_mass(rows), cdf(rows * C);
            for (size_t r = 0; r < rows; ++r) {
                double sum = 0, acc = 0;
                for (size_t j = 0; j < C; ++j) sum += cells.area[r * C + j];
                for (size_t j = 0; j < C; ++j) {
                    acc += sum > 0 ? cells.area[r * C + j] : 1.0;
                    cdf[r * C + j] = (ScalarFloat) (j + 1 == C ? 1.0 : acc / (sum > 0 ? sum : C));
                }
                row_mass[r] = (ScalarFloat) sum;
            }
            m_rows = DiscreteDistribution<Float>(row_mass.data(), rows);
            m_row_cdf = dr::load<FloatStorage>(cdf.data(), cdf.size());
            return;
        }
        // Entries in proportion to their (u, v) area within their cell: the
        // density is uniform over the cell's region (see the top)
        const size_t n = cells.entries.size();
        std::vector<ScalarFloat> pmf(n), geometry(EntryFields * n), rho_entry(n), rho(cells.area.size(), 0.f);
        std::vector<uint32_t> surface(n);
        const double C2 = (double) m_per_side * m_per_side;
        for (size_t k = 0; k < n; ++k) {
            const vecsurf::AreaEntry &e = cells.entries[k];
            double cell_uv = cells.uv_area[e.cell];
            pmf[k] = (ScalarFloat) (cell_uv > 0 ? e.uv_area() * cells.area[e.cell] / cell_uv : 0.0);
            ScalarFloat *g = &geometry[EntryFields * k];
            g[0] = (ScalarFloat) e.a[0]; g[1] = (ScalarFloat) e.a[1];
            g[2] = (ScalarFloat) e.e1[0]; g[3] = (ScalarFloat) e.e1[1];
            g[4] = (ScalarFloat) e.e2[0]; g[5] = (ScalarFloat) e.e2[1];
            g[6] = e.triangle ? 1.f : 0.f;
            surface[k] = e.surface;
            // The cell's probability over its region's share of the cell
            double whole = cells.cell_uv_size[e.surface] / C2;
            double r = cell_uv > 0 ? cells.area[e.cell] / cells.total * whole / cell_uv : 0.0;
            rho_entry[k] = (ScalarFloat) r;
            rho[e.cell] = (ScalarFloat) r;
        }
        m_distr = DiscreteDistribution<Float>(pmf.data(), pmf.size());
        m_geometry = dr::load<FloatStorage>(geometry.data(), geometry.size());
        m_entry_surface = dr::load<UInt32Storage>(surface.data(), surface.size());
        m_entry_rho = dr::load<FloatStorage>(rho_entry.data(), rho_entry.size());
        m_cell_rho = dr::load<FloatStorage>(rho.data(), rho.size());
    }

    bool empty() const { return m_distr.empty(); }
    size_t size() const { return m_distr.size(); }

    /// The parameter point for a sample of [0, 1]^2, and its cell's probability.
    std::pair<ParameterPoint, Float> sample(const Interaction &I, const Point2f &sample,
                                            Mask active) const {
        if (m_trimmed) return sample_entry(I, sample, active);
        const uint32_t C = (uint32_t) m_per_side;
        auto [row, sx, row_pmf] = m_rows.sample_reuse_pmf(sample.x(), active);
        auto [j, sy] = in_row(row, sample.y(), active);
        UInt32 surface = row / C, i = row - surface * C, cell = row * C + j;
        ScalarFloat inv_c = 1.f / (ScalarFloat) C;
        ParameterPoint q;
        q.surface = surface;
        q.R = I.ranges_of(surface, active);
        q.u = dr::clip(q.R.u_min + (Float(i) + dr::clip(sx, 0.f, 1.f)) * inv_c * q.R.su,
                       q.R.u_lo, q.R.u_hi);
        q.v = dr::clip(q.R.v_min + (Float(j) + dr::clip(sy, 0.f, 1.f)) * inv_c * q.R.sv,
                       q.R.v_lo, q.R.v_hi);
        // The cell's probability as pdf_position reads it (the product of
        // the two picks' up to rounding)
        return { q, m_distr.eval_pmf_normalized(cell, active) };
    }

    /// The sample that gives q (the inverse of sample()).
    /// Untrimmed figures only (a trimmed one hands out no silhouettes).
    Point2f invert(const ParameterPoint &q, Mask active) const {
        if (m_trimmed) return dr::zeros<Point2f>(dr::width(q.u));
        const uint32_t C = (uint32_t) m_per_side;
        auto [cell, fu, fv] = cell_of(q);
        UInt32 row = cell / C, j = cell - row * C;
        Float pmf = m_rows.eval_pmf_normalized(row, active);
        Float x = m_rows.eval_cdf_normalized(row, active) - pmf + fu * pmf;
        Float hi = dr::gather<Float>(m_row_cdf, cell, active),
              lo = dr::gather<Float>(m_row_cdf, cell - 1, active && j > 0u);
        return { x, dr::fmadd(hi - lo, fv, lo) };
    }

    /// The probability of q's cell (with trims: spread over its region's
    /// share of the cell, as density() reads it).
    Float cell_pmf(const ParameterPoint &q, Mask active) const {
        if (m_trimmed) return dr::gather<Float>(m_cell_rho, std::get<0>(cell_of(q)), active);
        return m_distr.eval_pmf_normalized(std::get<0>(cell_of(q)), active);
    }

    /// Density by area at F(u, v) (F_u, F_v there) for q's cell probability.
    Float density(const Float &cell_pmf, const ParameterPoint &q, const Vector3f &fu,
                  const Vector3f &fv) const {
        return cell_density(cell_pmf, q, fu, fv, m_per_side);
    }

private:
    /// The column of row `row` for the sample y, and y's place inside it.
    std::pair<UInt32, Float> in_row(const UInt32 &row, const Float &y, Mask active) const {
        const uint32_t C = (uint32_t) m_per_side;
        UInt32 first = row * C;
        UInt32 j = dr::binary_search<UInt32>(0, C - 1, [&](const UInt32 &k) {
            return dr::gather<Float>(m_row_cdf, first + k, active) < y;
        });
        Float hi = dr::gather<Float>(m_row_cdf, first + j, active),
              lo = dr::gather<Float>(m_row_cdf, first + j - 1, active && j > 0u);
        return { j, dr::select(hi > lo, (y - lo) / (hi - lo), 0.5f) };
    }

    /// A trimmed figure's sample: an entry by its share of the area, a point
    /// uniform in it (a triangle folds the square's far half onto its near one).
    std::pair<ParameterPoint, Float> sample_entry(const Interaction &I, const Point2f &sample,
                                                  Mask active) const {
        auto [k, sx, pmf] = m_distr.sample_reuse_pmf(sample.x(), active);
        (void) pmf;
        Float g[EntryFields];
        for (uint32_t f = 0; f < EntryFields; ++f)
            g[f] = dr::gather<Float>(m_geometry, k * EntryFields + f, active);
        Float s = dr::clip(sx, 0.f, 1.f), t = sample.y();
        Mask fold = g[6] > 0.5f && s + t > 1.f;
        s = dr::select(fold, 1.f - s, s);
        t = dr::select(fold, 1.f - t, t);
        ParameterPoint q;
        q.surface = dr::gather<UInt32>(m_entry_surface, k, active);
        q.R = I.ranges_of(q.surface, active);
        q.u = dr::clip(g[0] + s * g[2] + t * g[4], q.R.u_lo, q.R.u_hi);
        q.v = dr::clip(g[1] + s * g[3] + t * g[5], q.R.v_lo, q.R.v_hi);
        return { q, dr::gather<Float>(m_entry_rho, k, active) };
    }

    /// The index of q's cell (surface k's cells after those of surfaces
    /// 0 .. k-1, row by row along u) and q's place inside it, in [0, 1]^2.
    std::tuple<UInt32, Float, Float> cell_of(const ParameterPoint &q) const {
        const int C = m_per_side;
        auto index = [&](const Float &x, const Float &lo, const Float &size, Float &frac) {
            Float y = (x - lo) / size * (ScalarFloat) C;
            Int32 k = dr::clip(dr::floor2int<Int32>(y), 0, C - 1);
            frac = y - Float(k);
            return UInt32(k);
        };
        Float fu, fv;
        UInt32 i = index(q.u, q.R.u_min, q.R.su, fu), j = index(q.v, q.R.v_min, q.R.sv, fv);
        return { q.surface * (uint32_t) (C * C) + i * (uint32_t) C + j, fu, fv };
    }

    using FloatStorage = DynamicBuffer<Float>;
    using UInt32Storage = DynamicBuffer<UInt32>;
    static constexpr uint32_t EntryFields = 7;  ///< a, e1, e2, triangle

    DiscreteDistribution<Float> m_distr;  ///< over cells, or a trimmed figure's entries
    DiscreteDistribution<Float> m_rows;   ///< untrimmed: over rows (surface, i)
    FloatStorage m_row_cdf;               ///< untrimmed: per row, the cumulative share of its cells
    int m_per_side = 0;
    bool m_trimmed = false;
    FloatStorage m_geometry, m_entry_rho, m_cell_rho;
    UInt32Storage m_entry_surface;
};

NAMESPACE_END(mitsuba)
