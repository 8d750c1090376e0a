/*
    part_file.h -- a CAD part as the STEP importer writes it (docs/cad.md,
    `python -m vecsurf import`): faces, each its trim loops and the surfaces
    that make it, expressions in the face's (u, v) or rational Bezier patches
    over parts of its parameter rectangle. Errors name the file and the line.
*/

#pragma once

#include "surfaces/surface.h"

#include <array>
#include <fstream>
#include <map>
#include <sstream>
#include <stdexcept>
#include <string>

namespace vecsurf {

struct PartError : std::runtime_error {
    using std::runtime_error::runtime_error;
};

struct PartFace {
    std::string type;       ///< plane, cylinder, ..., bspline (as the importer names it)
    int64_t step_index = 0; ///< its place in the STEP file's faces
    int32_t color = -1;     ///< index into Part::colors, -1 for none
};

struct Part {
    std::vector<std::array<double, 3>> colors;
    std::vector<PartFace> faces;
    std::vector<Surface> surfaces;                 ///< in file order; Surface::face says whose
    std::vector<std::array<std::string, 3>> expr;  ///< x, y, z per surface (empty for a patch)
};

/// Does the file begin with the word `vecsurf-part`?
inline bool is_part_file(const std::string &path) {
    std::ifstream in(path);
    std::string word;
    return (bool) (in >> word) && word == "vecsurf-part";
}

class PartReader {
public:
    PartReader(std::istream &in, const std::string &name) : m_in(in), m_name(name) { }

    Part read() {
        Part part;
        expect_word(next_line(), "vecsurf-part");
        if (number(1, "the format version") != 1) fail("only version 1 of the format is known");
        expect_word(next_line(), "colors");
        size_t colors = count("the number of colours");
        for (size_t k = 0; k < colors; ++k) {
            next_line();
            std::array<double, 3> c;
            for (int a = 0; a < 3; ++a) c[a] = number(a, "a colour r g b");
            end_of_line();
            part.colors.push_back(c);
        }
        expect_word(next_line(), "faces");
        size_t faces = count("the number of faces");
        for (size_t f = 0; f < faces; ++f) read_face(part, (uint32_t) f);
        expect_word(next_line(), "end");
        std::string line;
        while (std::getline(m_in, line)) {
            ++m_line;
            if (line.find_first_not_of(" \t\r") != std::string::npos && line[0] != '#')
                fail("text after 'end'");
        }
        if (part.surfaces.empty()) fail("the part has no surface");
        return part;
    }

private:
    void read_face(Part &part, uint32_t f) {
        PartFace face;
        expect_word(next_line(), "face");
        face.type = word(1, "the face's type");
        face.step_index = (int64_t) number(2, "the face's index in the STEP file");
        double surfaces = number(3, "the number of surfaces of the face");
        if (!(surfaces >= 1 && surfaces == std::floor(surfaces)))
            fail("a face needs a whole number >= 1 of surfaces");
        end_of_line();
        expect_word(next_line(), "color");
        face.color = (int32_t) number(1, "the face's colour index");
        if (face.color < -1 || face.color >= (int32_t) part.colors.size())
            fail("colour index out of range (-1 for none, or 0 to the number of colours - 1)");
        auto trim = std::make_shared<Trim>();
        expect_word(next_line(), "tolerance");
        trim->tolerance = number(1, "the face's tolerance");
        if (!(trim->tolerance >= 0)) fail("the tolerance must be >= 0");
        expect_word(next_line(), "range");
        double range[4];
        for (int k = 0; k < 4; ++k) range[k] = number(1 + k, "the face's range u_min u_max v_min v_max");
        if (!(range[0] < range[1] && range[2] < range[3])) fail("the face's range is empty");
        expect_word(next_line(), "loops");
        size_t loops = count("the number of loops");
        for (size_t l = 0; l < loops; ++l) {
            expect_word(next_line(), "loop");
            size_t points = count("the number of points of a loop");
            if (points < 3) fail("a loop needs at least 3 points");
            std::vector<double> uv;
            for (size_t k = 0; k < points; ++k) {
                next_line();
                uv.push_back(number(0, "a loop point u v"));
                uv.push_back(number(1, "a loop point u v"));
                end_of_line();
            }
            trim->add_loop(uv);
        }
        if (loops == 0) fail("a face needs at least one loop");
        trim->finish(range[0], range[1], range[2], range[3]);
        std::shared_ptr<const Trim> shared = trim;
        for (size_t k = 0; k < (size_t) surfaces; ++k) {
            Surface s;
            std::array<std::string, 3> expr;
            std::string kind = word(0, "'expression' or 'patch'", true);
            if (kind == "expression") {
                read_rect(s, 1);
                end_of_line();
                Parser parser({ { "pi", 3.14159265358979323846 }, { "e", 2.71828182845904523536 } }, {});
                for (int a = 0; a < 3; ++a) {
                    next_line();
                    std::string key = word(0, "x, y or z");
                    if (key != std::string(1, "xyz"[a])) fail(std::string("expected '") + "xyz"[a] + " <expression>'");
                    expr[a] = rest_of_line();
                    try {
                        parser.program().out[a] = parser.parse(expr[a]);
                    } catch (const ExpressionError &e) {
                        fail(e.what());
                    }
                }
                s.program = parser.program();
                Parser::pair_sincos(s.program);
                s.program.mark_dependencies();
                // the expression's (u, v) are the face's
            } else if (kind == "patch") {
                BezierPatch &p = s.patch;
                s.is_patch = true;
                p.rational = true;
                for (int a = 0; a < 2; ++a) {
                    double d = number(1 + a, "the patch's degrees m n");
                    if (!(d >= 1 && d <= MaxBezierDegree && d == std::floor(d)))
                        fail("a patch's degree must be a whole number from 1 to " + std::to_string(MaxBezierDegree));
                    (a ? p.deg_v : p.deg_u) = (int) d;
                }
                double r[4];
                for (int a = 0; a < 4; ++a) r[a] = number(3 + a, "the patch's rectangle u0 u1 v0 v1");
                end_of_line();
                if (!(r[0] < r[1] && r[2] < r[3])) fail("the patch's rectangle is empty");
                s.face_u0 = r[0]; s.face_su = r[1] - r[0];
                s.face_v0 = r[2]; s.face_sv = r[3] - r[2];
                p.control.assign(4 * p.points(), 0.0);
                for (size_t q = 0; q < p.points(); ++q) {
                    next_line();
                    double x[4];
                    for (int a = 0; a < 4; ++a) x[a] = number(a, "a control point x y z w");
                    end_of_line();
                    if (!(x[3] > 0) || !std::isfinite(x[0] + x[1] + x[2] + x[3]))
                        fail("a control point must be finite with a weight > 0");
                    size_t i = q % (size_t) (p.deg_u + 1), j = q / (size_t) (p.deg_u + 1);
                    double *c = &p.control[4 * (i * (p.deg_v + 1) + j)];
                    for (int a = 0; a < 3; ++a) c[a] = x[a] * x[3];
                    c[3] = x[3];
                }
            } else {
                fail("expected 'expression' or 'patch', found '" + kind + "'");
            }
            s.trim = shared;
            s.face = f;
            part.surfaces.push_back(std::move(s));
            part.expr.push_back(expr);
        }
        part.faces.push_back(face);
    }

    void read_rect(Surface &s, size_t first) {
        s.u_min = number(first, "the surface's rectangle u0 u1 v0 v1");
        s.u_max = number(first + 1, "the surface's rectangle u0 u1 v0 v1");
        s.v_min = number(first + 2, "the surface's rectangle u0 u1 v0 v1");
        s.v_max = number(first + 3, "the surface's rectangle u0 u1 v0 v1");
        if (!(s.u_min < s.u_max && s.v_min < s.v_max)) fail("the surface's rectangle is empty");
    }

    [[noreturn]] void fail(const std::string &what) const {
        std::ostringstream oss;
        oss << m_name << ", line " << m_line << ": " << what;
        throw PartError(oss.str());
    }

    /// The next line that is neither blank nor a comment, split into tokens.
    const std::vector<std::string> &next_line() {
        std::string line;
        while (std::getline(m_in, line)) {
            ++m_line;
            if (!line.empty() && line.back() == '\r') line.pop_back();
            size_t p = line.find_first_not_of(" \t");
            if (p == std::string::npos || line[p] == '#') continue;
            m_text = line;
            std::istringstream ls(line);
            m_tok.clear();
            for (std::string t; ls >> t;) m_tok.push_back(t);
            return m_tok;
        }
        fail("the file ends early (is it truncated?)");
    }
    void expect_word(const std::vector<std::string> &tok, const char *w) {
        if (tok.empty() || tok[0] != w) fail(std::string("expected '") + w + "'" +
                                             (tok.empty() ? "" : ", found '" + tok[0] + "'"));
    }
    /// Token k of the current line (with `fresh`, of the next line).
    std::string word(size_t k, const char *what, bool fresh = false) {
        if (fresh) next_line();
        if (k >= m_tok.size()) fail(std::string("expected ") + what);
        return m_tok[k];
    }
    double number(size_t k, const char *what) {
        std::string t = word(k, what);
        char *end = nullptr;
        double x = std::strtod(t.c_str(), &end);
        if (end == t.c_str() || *end != '\0' || !std::isfinite(x))
            fail("'" + t + "' is not a finite number (expected " + what + ")");
        m_last = k;
        return x;
    }
    size_t count(const char *what) {
        double x = number(1, what);
        if (!(x >= 0 && x <= 1e8 && x == std::floor(x))) fail(std::string(what) + " must be a whole number");
        end_of_line();
        return (size_t) x;
    }
    void end_of_line() {
        if (m_tok.size() > m_last + 1) fail("unexpected '" + m_tok[m_last + 1] + "' at the end of the line");
    }
    std::string rest_of_line() const {
        size_t p = m_text.find_first_not_of(" \t");
        p = m_text.find_first_of(" \t", p);  // past the key
        p = p == std::string::npos ? p : m_text.find_first_not_of(" \t", p);
        return p == std::string::npos ? std::string() : m_text.substr(p);
    }

    std::istream &m_in;
    std::string m_name, m_text;
    std::vector<std::string> m_tok;
    size_t m_line = 0, m_last = 0;
};

inline Part read_part_file(const std::string &path) {
    std::ifstream in(path);
    if (!in) throw PartError("cannot open " + path);
    return PartReader(in, path).read();
}

} // namespace vecsurf
