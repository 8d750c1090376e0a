/*
    area_sampling.h -- the surface's area over a grid of parameter cells.

    One table serves both the shape's surface_area() and, when the shape is
    an area emitter, sampling positions by area: cell (i, j) gets the area
    of F over it (4-point Gauss-Legendre of |F_u x F_v|), a cell is picked
    with probability proportional to that area, and (u, v) is uniform inside
    it. The density by area at F(u, v) in cell (i, j) is then
        p = (A_ij / A) / (du dv |F_u x F_v|(u, v)).
*/

#pragma once

#include "surface.h"

#include <vector>

namespace vecsurf {

struct AreaCells {
    static constexpr int Cells = 64;  ///< per parameter, so 4 096 cells
    double du = 0, dv = 0;            ///< cell size in parameter units
    std::vector<double> area;         ///< index i * Cells + j, i along u
    double total = 0;
};

/// Areas of the Cells x Cells parameter cells of s.
inline AreaCells integrate_cell_areas(const Surface &s) {
    const int C = AreaCells::Cells;
    const double x[4] = { -0.8611363115940526, -0.3399810435848563,
                          0.3399810435848563, 0.8611363115940526 };
    const double w[4] = { 0.3478548451374538, 0.6521451548625461,
                          0.6521451548625461, 0.3478548451374538 };
    AreaCells cells;
    cells.du = (s.u_max - s.u_min) / C;
    cells.dv = (s.v_max - s.v_min) / C;
    cells.area.assign((size_t) C * C, 0.0);
    for (int i = 0; i < C; ++i)
        for (int j = 0; j < C; ++j) {
            double a = 0;
            for (int p = 0; p < 4; ++p)
                for (int q = 0; q < 4; ++q) {
                    double u = s.u_min + cells.du * (i + 0.5 + 0.5 * x[p]),
                           v = s.v_min + cells.dv * (j + 0.5 + 0.5 * x[q]);
                    SurfacePoint sp = s.eval(u, v);
                    a += w[p] * w[q] * norm(cross(sp.fu, sp.fv));
                }
            a *= cells.du * cells.dv * 0.25;
            cells.area[(size_t) i * C + j] = a;
            cells.total += a;
        }
    return cells;
}

} // namespace vecsurf
