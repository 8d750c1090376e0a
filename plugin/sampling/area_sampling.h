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
*/

#pragma once

#include <mitsuba/core/distr_1d.h>

#include "trace/figure_interaction.h"
#include "surfaces/surface.h"

#include <vector>

namespace vecsurf {

struct AreaCells {
    int per_side = 64;         ///< cells per parameter of each surface
    std::vector<double> area;  ///< surface k's cell (i, j) at (k C + i) C + j, i along u
    double total = 0;
};

/// Areas of the C x C parameter cells of every surface of a figure.
inline AreaCells integrate_cell_areas(const std::vector<Surface> &surfaces, int C) {
    const double *x = GaussLegendreX, *w = GaussLegendreW;
    AreaCells cells;
    cells.per_side = C;
    cells.area.assign(surfaces.size() * C * C, 0.0);
    for (size_t k = 0; k < surfaces.size(); ++k) {
        const Surface &s = surfaces[k];
        double du = (s.u_max - s.u_min) / C, dv = (s.v_max - s.v_min) / C;
        for (int i = 0; i < C; ++i)
            for (int j = 0; j < C; ++j) {
                double a = 0;
                for (int p = 0; p < 4; ++p)
                    for (int q = 0; q < 4; ++q) {
                        double u = s.u_min + du * (i + 0.5 + 0.5 * x[p]),
                               v = s.v_min + dv * (j + 0.5 + 0.5 * x[q]);
                        SurfacePoint sp = s.eval(u, v);
                        a += w[p] * w[q] * norm(cross(sp.fu, sp.fv));
                    }
                a *= du * dv * 0.25;
                cells.area[(k * C + i) * C + j] = a;
                cells.total += a;
            }
    }
    return cells;
}

} // namespace vecsurf

NAMESPACE_BEGIN(mitsuba)

/// Parameter points sampled by area from the table of cells (see the top).
template <typename Float, typename Spectrum> class AreaSampler {
public:
    MI_IMPORT_TYPES()
    using Interaction = FigureInteraction<Float, Spectrum>;
    using ParameterPoint = typename Interaction::ParameterPoint;

    void build(const vecsurf::AreaCells &cells) {
        std::vector<ScalarFloat> pmf(cells.area.begin(), cells.area.end());
        m_distr = DiscreteDistribution<Float>(pmf.data(), pmf.size());
        m_per_side = cells.per_side;
    }

    bool empty() const { return m_distr.empty(); }
    size_t size() const { return m_distr.size(); }

    /// The parameter point for a sample of [0, 1]^2, and its cell's probability.
    std::pair<ParameterPoint, Float> sample(const Interaction &I, const Point2f &sample,
                                            Mask active) const {
        const uint32_t C = (uint32_t) m_per_side;
        auto [cell, sx, cell_pmf] = m_distr.sample_reuse_pmf(sample.x(), active);
        UInt32 surface = cell / (C * C), rest = cell - surface * (C * C);
        UInt32 i = rest / C, j = rest - i * C;
        ScalarFloat inv_c = 1.f / (ScalarFloat) C;
        ParameterPoint q;
        q.surface = surface;
        q.R = I.ranges_of(surface, active);
        q.u = dr::clip(q.R.u_min + (Float(i) + dr::clip(sx, 0.f, 1.f)) * inv_c * q.R.su,
                       q.R.u_lo, q.R.u_hi);
        q.v = dr::clip(q.R.v_min + (Float(j) + sample.y()) * inv_c * q.R.sv, q.R.v_lo, q.R.v_hi);
        return { q, cell_pmf };
    }

    /// The sample that gives q (the inverse of sample()).
    Point2f invert(const ParameterPoint &q, Mask active) const {
        auto [cell, fu, fv] = cell_of(q);
        Float pmf = m_distr.eval_pmf_normalized(cell, active);
        return { m_distr.eval_cdf_normalized(cell, active) - pmf + fu * pmf, fv };
    }

    /// The probability of q's cell.
    Float cell_pmf(const ParameterPoint &q, Mask active) const {
        return m_distr.eval_pmf_normalized(std::get<0>(cell_of(q)), active);
    }

    /// Density by area at F(u, v) (F_u, F_v there): the cell's probability
    /// spread uniformly over its (u, v) rectangle, divided by |F_u x F_v|.
    Float density(const Float &cell_pmf, const ParameterPoint &q, const Vector3f &fu,
                  const Vector3f &fv) const {
        ScalarFloat inv_cells = 1.f / (ScalarFloat) (m_per_side * m_per_side);
        Float jacobian = dr::norm(dr::cross(fu, fv)) * q.R.su * q.R.sv * inv_cells;
        // At a pole the element vanishes: no finite density, and no sample lands there
        return dr::select(jacobian > 0.f, cell_pmf / jacobian, 0.f);
    }

private:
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

    DiscreteDistribution<Float> m_distr;
    int m_per_side = 0;
};

NAMESPACE_END(mitsuba)
