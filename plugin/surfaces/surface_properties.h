/*
    surface_properties.h -- reading a vector-defined surface from a plugin's
    properties. Shared by `vectorsurface` and `vectormesh`, so that both read
    exactly the same surface from exactly the same parameters.
*/

#pragma once

#include <mitsuba/core/fresolver.h>
#include <mitsuba/core/logger.h>
#include <mitsuba/core/properties.h>

#include "surfaces/part_file.h"
#include "surfaces/surface.h"

#include <array>
#include <map>

NAMESPACE_BEGIN(mitsuba)

/// Names of one surface's parameters; the second, third, ... surface of a
/// figure use them with the suffix 1, 2, ... (x1, y1, z1, u_min1, ...).
inline const char *const *surface_parameter_names() {
    static const char *names[] = { "x", "y", "z", "u_min", "u_max", "v_min", "v_max", nullptr };
    return names;
}

/// Parameters of either plugin that are not named constants of the surface.
inline bool vecsurf_reserved(std::string_view name) {
    static const char *reserved[] = {
        "filename", "flip_normals", "to_world",
        // read by Mitsuba's Shape itself
        "silhouette_sampling_weight",
        // vectorsurface's classification tree
        "gamma", "min_distance", "max_depth", "neighbors", "split", "max_normal_angle",
        "max_samples", "accuracy_source", "compute_all", "traversal_only", "emitter_sampling",
        "compile_formula",
        // vectormesh's tessellation
        "u_res", "v_res", "chord_error", "max_triangles"
    };
    for (const char *r : reserved)
        if (name == r) return true;
    for (const char *const *p = surface_parameter_names(); *p; ++p) {
        std::string_view base(*p);
        if (name.substr(0, base.size()) != base) continue;
        std::string_view rest = name.substr(base.size());
        if (rest.find_first_not_of("0123456789") == std::string_view::npos) return true;
    }
    return false;
}

/// A figure: the surfaces one classification tree holds.
struct Figure {
    std::vector<vecsurf::Surface> surfaces;
    std::vector<std::array<std::string, 3>> expr;  ///< x, y, z of each expression surface
    std::string filename;                           ///< the patch or part file, if any
    /// A CAD part's faces and colours (docs/cad.md); empty otherwise
    std::vector<vecsurf::PartFace> faces;
    std::vector<std::array<double, 3>> colors;
    bool is_part() const { return !faces.empty(); }
    /// The named constants, shared by all surfaces: every program's parameters
    std::vector<std::string> constant_names;

    std::vector<double> constant_values() const {
        return surfaces.empty() ? std::vector<double>() : surfaces[0].program.params;
    }
    void set_constant_values(const std::vector<double> &values) {
        for (auto &s : surfaces) s.program.params = values;
    }
};

/**
 * Parse one expression surface: x, y, z, the ranges (all with `suffix`), using
 * the named constants of `parser`. `ClassName` names the plugin in the
 * messages (and is what Mitsuba's Throw macro reads).
 */
inline vecsurf::Surface read_expression_surface(const Properties &props, const char *ClassName,
                                                vecsurf::Parser &parser,
                                                const std::string &suffix,
                                                std::array<std::string, 3> &expr) {
    using PType = Properties::Type;
    vecsurf::Surface s;
    auto range = [&](const std::string &name, double def) -> double {
        if (!props.has_property(name)) return def;
        double value;
        if (props.type(name) == PType::String) {
            std::string text = props.get<std::string>(name);
            try {
                value = parser.parse_constant(text);
            } catch (const vecsurf::ExpressionError &e) {
                Throw("%s: parameter '%s': %s", ClassName, name, e.what());
            }
        } else if (props.type(name) == PType::Integer) {
            value = (double) props.get<int64_t>(name);
        } else {
            value = (double) props.get<double>(name);
        }
        if (!std::isfinite(value))
            Throw("%s: parameter '%s' is not finite (%f)", ClassName, name, value);
        return value;
    };
    s.u_min = range("u_min" + suffix, 0.0);
    s.u_max = range("u_max" + suffix, 1.0);
    s.v_min = range("v_min" + suffix, 0.0);
    s.v_max = range("v_max" + suffix, 1.0);
    if (!(s.u_min < s.u_max))
        Throw("%s: 'u_min%s' (%f) must be smaller than 'u_max%s' (%f)", ClassName, suffix,
              s.u_min, suffix, s.u_max);
    if (!(s.v_min < s.v_max))
        Throw("%s: 'v_min%s' (%f) must be smaller than 'v_max%s' (%f)", ClassName, suffix,
              s.v_min, suffix, s.v_max);

    vecsurf::Parser local = parser;  // a program of its own, the same constants
    for (int i = 0; i < 3; ++i) {
        std::string name = std::string(1, "xyz"[i]) + suffix;
        if (!props.has_property(name))
            Throw("%s: parameter '%s' is missing: give the %c coordinate of the surface as "
                  "<string name=\"%s\" value=\"...\"/>, an expression in u and v", ClassName,
                  name, "xyz"[i], name);
        if (props.type(name) != PType::String)
            Throw("%s: parameter '%s' must be a string holding an expression in u and v",
                  ClassName, name);
        expr[i] = props.get<std::string>(name);
        try {
            local.program().out[i] = local.parse(expr[i]);
        } catch (const vecsurf::ExpressionError &e) {
            Throw("%s: parameter '%s': %s", ClassName, name, e.what());
        }
    }
    s.program = local.program();
    vecsurf::Parser::pair_sincos(s.program);
    s.program.mark_dependencies();
    return s;
}

/**
 * Parse the figure (without to_world): the Bézier patches of `filename`, or
 * the expression surface x, y, z followed by x1, y1, z1, x2, ... while given.
 */
inline Figure read_figure(const Properties &props, const char *ClassName) {
    using PType = Properties::Type;
    Figure fig;
    if (props.has_property("filename")) {
        for (const char *const *p = surface_parameter_names(); *p; ++p)
            if (props.has_property(*p))
                Throw("%s: give either 'filename' (Bezier patches or a CAD part) or the expressions x, y, "
                      "z, not both ('%s' is set)", ClassName, *p);
        std::string name = props.get<std::string>("filename");
        fs::path path = file_resolver()->resolve(name);
        if (!fs::exists(path))
            Throw("%s: parameter 'filename': the patch file \"%s\" does not exist (looked "
                  "for it on the file resolver's paths, relative to the scene)", ClassName, name);
        fig.filename = path.string();
        if (vecsurf::is_part_file(fig.filename)) {
            try {
                vecsurf::Part part = vecsurf::read_part_file(fig.filename);
                fig.surfaces = std::move(part.surfaces);
                fig.expr = std::move(part.expr);
                fig.faces = std::move(part.faces);
                fig.colors = std::move(part.colors);
            } catch (const vecsurf::PartError &e) {
                Throw("%s: parameter 'filename': %s", ClassName, e.what());
            }
            return fig;
        }
        std::vector<vecsurf::BezierPatch> patches;
        try {
            patches = vecsurf::read_bpt_file(fig.filename);
        } catch (const vecsurf::BezierError &e) {
            Throw("%s: parameter 'filename': %s", ClassName, e.what());
        }
        for (auto &patch : patches) {
            vecsurf::Surface s;
            s.is_patch = true;
            s.patch = std::move(patch);
            fig.surfaces.push_back(std::move(s));
        }
        return fig;
    }

    std::map<std::string, double> constants = { { "pi", dr::Pi<double> },
                                                 { "e", dr::E<double> } };
    std::vector<std::pair<std::string, double>> parameters;
    for (auto &k : props) {
        std::string name(k.name());
        if (vecsurf_reserved(name) || (k.type() != PType::Float && k.type() != PType::Integer))
            continue;
        if (name == "u" || name == "v" || name == "pi" || name == "e")
            Throw("%s: the property '%s' has a reserved name (u, v, pi and e are built in); "
                  "rename it", ClassName, name);
        double value = k.type() == PType::Float ? (double) k.template get<double>()
                                                : (double) k.template get<int64_t>();
        if (!std::isfinite(value))
            Throw("%s: the constant '%s' is not finite (%f)", ClassName, name, value);
        parameters.emplace_back(name, value);
        fig.constant_names.push_back(name);
    }
    vecsurf::Parser parser(constants, parameters);
    for (int k = 0;; ++k) {
        std::string suffix = k == 0 ? "" : std::to_string(k);
        if (k > 0 && !props.has_property("x" + suffix) && !props.has_property("y" + suffix) &&
            !props.has_property("z" + suffix))
            break;
        fig.expr.emplace_back();
        fig.surfaces.push_back(
            read_expression_surface(props, ClassName, parser, suffix, fig.expr.back()));
    }
    return fig;
}

/// Copy an affine transform into the surface (F is evaluated in world space).
template <typename ScalarTransform>
void set_to_world(vecsurf::Surface &s, const ScalarTransform &M) {
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 4; ++c)
            s.to_world[r][c] = (double) M.matrix(r, c);
    // A trim's tolerance grows with the longest axis to_world stretches
    s.trim_scale = 0;
    for (int c = 0; c < 3; ++c)
        s.trim_scale = std::max(s.trim_scale, std::sqrt(s.to_world[0][c] * s.to_world[0][c] +
                                                        s.to_world[1][c] * s.to_world[1][c] +
                                                        s.to_world[2][c] * s.to_world[2][c]));
}

NAMESPACE_END(mitsuba)
