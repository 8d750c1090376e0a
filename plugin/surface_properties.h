/*
    surface_properties.h -- reading a vector-defined surface from a plugin's
    properties. Shared by `vectorsurface` and `vectormesh`, so that both read
    exactly the same surface from exactly the same parameters.
*/

#pragma once

#include <mitsuba/core/logger.h>
#include <mitsuba/core/properties.h>

#include "surface.h"

NAMESPACE_BEGIN(mitsuba)

/// Parameters of either plugin that are not named constants of the surface.
inline bool vecsurf_reserved(std::string_view name) {
    static const char *reserved[] = {
        "x", "y", "z", "u_min", "u_max", "v_min", "v_max", "flip_normals", "to_world",
        // vectorsurface's classification tree
        "gamma", "min_distance", "max_depth", "neighbors", "split", "max_normal_angle",
        "max_samples", "accuracy_source", "compute_all",
        // vectormesh's tessellation
        "u_res", "v_res", "chord_error", "max_triangles"
    };
    for (const char *r : reserved)
        if (name == r) return true;
    return false;
}

/**
 * Parse x, y, z, the ranges and the named constants into a Surface (without
 * to_world). `ClassName` names the plugin in the messages (and is what
 * Mitsuba's Throw macro reads).
 */
inline vecsurf::Surface read_surface(const Properties &props, const char *ClassName,
                                     std::string expr[3]) {
    using PType = Properties::Type;
    std::map<std::string, double> constants = { { "pi", dr::Pi<double> },
                                                 { "e", dr::E<double> } };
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
        constants[name] = value;
    }

    vecsurf::Surface s;
    vecsurf::Parser parser(constants);
    auto range = [&](const char *name, double def) -> double {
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
    s.u_min = range("u_min", 0.0);
    s.u_max = range("u_max", 1.0);
    s.v_min = range("v_min", 0.0);
    s.v_max = range("v_max", 1.0);
    if (!(s.u_min < s.u_max))
        Throw("%s: 'u_min' (%f) must be smaller than 'u_max' (%f)", ClassName, s.u_min,
              s.u_max);
    if (!(s.v_min < s.v_max))
        Throw("%s: 'v_min' (%f) must be smaller than 'v_max' (%f)", ClassName, s.v_min,
              s.v_max);

    const char *names[3] = { "x", "y", "z" };
    for (int i = 0; i < 3; ++i) {
        if (!props.has_property(names[i]))
            Throw("%s: parameter '%s' is missing: give the %s coordinate of the surface as "
                  "<string name=\"%s\" value=\"...\"/>, an expression in u and v", ClassName,
                  names[i], names[i], names[i]);
        if (props.type(names[i]) != PType::String)
            Throw("%s: parameter '%s' must be a string holding an expression in u and v",
                  ClassName, names[i]);
        expr[i] = props.get<std::string>(names[i]);
        try {
            parser.program().out[i] = parser.parse(expr[i]);
        } catch (const vecsurf::ExpressionError &e) {
            Throw("%s: parameter '%s': %s", ClassName, names[i], e.what());
        }
    }
    s.program = parser.program();
    vecsurf::Parser::pair_sincos(s.program);
    s.program.mark_dependencies();
    return s;
}

/// Copy an affine transform into the surface (F is evaluated in world space).
template <typename ScalarTransform>
void set_to_world(vecsurf::Surface &s, const ScalarTransform &M) {
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 4; ++c)
            s.to_world[r][c] = (double) M.matrix(r, c);
}

NAMESPACE_END(mitsuba)
