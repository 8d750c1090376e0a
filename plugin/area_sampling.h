/*
    area_sampling.h -- the surface's area over a grid of parameter cells.

    One table serves both the shape's surface_area() and, when the shape is
    an area emitter, sampling positions by area: cell (i, j) of each surface
    of the figure gets the area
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
    int per_side = 64;         ///< cells per parameter of each surface
    std::vector<double> area;  ///< surface k's cell (i, j) at (k C + i) C + j, i along u
    double total = 0;
};

/// Areas of the C x C parameter cells of every surface of a figure.
inline AreaCells integrate_cell_areas(const std::vector<Surface> &surfaces, int C) {
    const double x[4] = { -0.8611363115940526, -0.3399810435848563,
                          0.3399810435848563, 0.8611363115940526 };
    const double w[4] = { 0.3478548451374538, 0.6521451548625461,
                          0.6521451548625461, 0.3478548451374538 };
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
