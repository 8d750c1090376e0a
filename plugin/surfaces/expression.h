/*
    expression.h -- the surface language of vecsurf.

    A surface F(u, v) = (x, y, z) is written as three expressions. They are
    parsed once, at load time, into one straight-line program (a DAG in
    topological order, common subexpressions shared, numbers folded). The
    shape's named constants are the program's parameters: an instruction
    loads parameter k, so that they can change (and carry gradients) without
    parsing again. The program is evaluated over a Jet: the value and its
    exact partial derivatives by forward-mode differentiation, to first or
    second order.

    The same evaluator runs on double (sampling, per-domain iteration: the
    parameters' current values) and on Dr.Jit's JIT types
    (compute_surface_interaction: the parameters as the shape's own floats,
    attached to the AD graph when they carry gradients), where each
    instruction traces to a few arithmetic operations and nothing else.
*/

#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <map>
#include <stdexcept>
#include <string>
#include <tuple>
#include <type_traits>
#include <vector>

namespace vecsurf {

/// Raised for any error in an expression; the message names the position.
struct ExpressionError : std::runtime_error {
    using std::runtime_error::runtime_error;
};

enum class Op : uint8_t {
    Const, U, V, Param,
    Add, Sub, Mul, Div, Neg, PowInt, Pow,
    Sin, Cos, Tan, Asin, Acos, Atan, Atan2,
    Sinh, Cosh, Tanh, Exp, Log, Sqrt, Abs, Min, Max,
    MulC, AddC  ///< a * c, a + c: a product or sum with a number, fused (Program::schedule)
};

struct Instr {
    Op op;
    uint32_t a = 0, b = 0;  ///< operand registers (instructions before this one)
    int32_t k = 0;          ///< exponent of PowInt, index of Param
    double c = 0.0;         ///< value of Const
    /// sin(a) and cos(a) of one argument are computed together by the first
    /// of the two (one sincos call): its partner's index, and a flag on the second
    int32_t partner = -1;
    bool by_partner = false;
};

/// Which instructions evaluate() runs.
enum class Pass { All, WithoutV, WithV };

/// An instruction with no operand (a, b unused).
inline bool is_leaf(Op op) { return op == Op::Const || op == Op::U || op == Op::V || op == Op::Param; }
/// An instruction that reads b as well as a.
inline bool reads_b(Op op) {
    return op == Op::Add || op == Op::Sub || op == Op::Mul || op == Op::Div || op == Op::Pow ||
           op == Op::Atan2 || op == Op::Min || op == Op::Max;
}

/// The maximum number of distinct nodes a surface may have (keeps the
/// evaluator's registers on the stack: no allocation in the inner loop).
constexpr size_t MaxInstructions = 1024;

/// Three outputs of one shared program.
struct Program {
    std::vector<Instr> code;
    std::array<uint32_t, 3> out{ { 0, 0, 0 } };
    /// Current values of the parameters (the named constants): Param k loads params[k].
    std::vector<double> params;
    /// Per instruction: does it depend on v? (The sampling evaluates the rest
    /// once per row of constant u.)
    std::vector<uint8_t> uses_v;
    /// The instructions each Pass runs, in order: without the numbers that only
    /// fused products and sums read, and without the second of each sin/cos
    /// pair (its partner writes it). Empty: every instruction runs.
    std::array<std::vector<uint32_t>, 3> schedule;
    /// The first-order evaluation as native code (compiled_formula.h): F, F_u,
    /// F_v placed by the 3 x 4 `to_world`, written to out[9]; null: interpreted
    using Native = void (*)(double u, double v, const double *params, const double *to_world, double *out);
    Native native = nullptr;
    size_t size() const { return code.size(); }
    /// Twice differentiable wherever it is defined: no abs, min, max.
    bool smooth() const {
        for (const Instr &in : code)
            if (in.op == Op::Abs || in.op == Op::Min || in.op == Op::Max) return false;
        return true;
    }

    void mark_dependencies() {
        uses_v.assign(code.size(), 0);
        for (size_t i = 0; i < code.size(); ++i) {
            const Instr &in = code[i];
            uses_v[i] = in.op == Op::V ||
                        (!is_leaf(in.op) && (uses_v[in.a] || (reads_b(in.op) && uses_v[in.b])));
        }
        make_schedule();
    }

private:
    /// Fuse each product or sum with a number into MulC / AddC (three
    /// multiplications of a jet for the five of a product with a constant jet,
    /// and one dispatch fewer when the number has no other reader), then list
    /// the instructions each pass runs.
    void make_schedule() {
        const size_t n = code.size();
        for (Instr &in : code) {
            if (in.op != Op::Mul && in.op != Op::Add) continue;
            bool a_num = code[in.a].op == Op::Const, b_num = code[in.b].op == Op::Const;
            if (a_num == b_num) continue;
            in.c = a_num ? code[in.a].c : code[in.b].c;
            in.a = a_num ? in.b : in.a;
            in.b = 0;
            in.op = in.op == Op::Mul ? Op::MulC : Op::AddC;
        }
        std::vector<uint8_t> read(n, 0);
        for (uint32_t o : out) read[o] = 1;
        for (const Instr &in : code) {
            if (!is_leaf(in.op)) read[in.a] = 1;
            if (reads_b(in.op)) read[in.b] = 1;
        }
        for (auto &s : schedule) s.clear();
        for (uint32_t i = 0; i < n; ++i) {
            const Instr &in = code[i];
            if (in.by_partner || (in.op == Op::Const && !read[i])) continue;
            schedule[(size_t) Pass::All].push_back(i);
            schedule[uses_v[i] ? (size_t) Pass::WithV : (size_t) Pass::WithoutV].push_back(i);
        }
    }
};


// -----------------------------------------------------------------------
//  Parser: recursive descent, building hash-consed, constant-folded nodes
// -----------------------------------------------------------------------

class Parser {
public:
    /// `constants` are numbers by name (pi, e), folded like numbers;
    /// `parameters` the shape's named constants, which the program loads
    /// (Param k is parameters[k]; a constant expression folds its value).
    Parser(const std::map<std::string, double> &constants,
           const std::vector<std::pair<std::string, double>> &parameters)
        : m_constants(constants), m_parameters(parameters) {
        for (const auto &p : parameters) m_program.params.push_back(p.second);
    }

    /// Parse one expression into the shared program; returns its register.
    /// With `allow_uv == false` the expression must be constant.
    uint32_t parse(const std::string &text, bool allow_uv = true) {
        m_text = text;
        m_pos = 0;
        m_allow_uv = allow_uv;
        skip_ws();
        if (m_pos == m_text.size())
            fail("the expression is empty");
        uint32_t r = expr();
        skip_ws();
        if (m_pos != m_text.size())
            fail(std::string("unexpected '") + m_text[m_pos] + "'");
        return r;
    }

    /// Evaluate a constant expression (range bounds such as "2*pi"), with
    /// the parameters' current values.
    double parse_constant(const std::string &text) {
        uint32_t r = parse(text, false);
        return m_program.code[r].c;
    }

    Program &program() { return m_program; }

    /// Pair sin(a) with cos(a) so that one sincos call serves both.
    static void pair_sincos(Program &p) {
        for (size_t i = 0; i < p.code.size(); ++i) {
            Instr &a = p.code[i];
            if ((a.op != Op::Sin && a.op != Op::Cos) || a.by_partner || a.partner >= 0)
                continue;
            Op other = a.op == Op::Sin ? Op::Cos : Op::Sin;
            for (size_t j = i + 1; j < p.code.size(); ++j)
                if (p.code[j].op == other && p.code[j].a == a.a) {
                    a.partner = (int32_t) j;
                    p.code[j].by_partner = true;
                    break;
                }
        }
    }

private:
    [[noreturn]] void fail(const std::string &what) const {
        throw ExpressionError(what + " at position " + std::to_string(m_pos + 1) +
                              " in \"" + m_text + "\"\n    " +
                              std::string(m_pos + 1, ' ') + "^");
    }

    void skip_ws() {
        while (m_pos < m_text.size() && std::isspace((unsigned char) m_text[m_pos]))
            ++m_pos;
    }

    bool accept(char c) {
        skip_ws();
        if (m_pos < m_text.size() && m_text[m_pos] == c) {
            ++m_pos;
            return true;
        }
        return false;
    }

    void expect(char c, const char *context) {
        if (!accept(c))
            fail(std::string("expected '") + c + "' " + context);
    }

    uint32_t expr() {
        uint32_t r = term();
        while (true) {
            if (accept('+')) r = node(Op::Add, r, term());
            else if (accept('-')) r = node(Op::Sub, r, term());
            else return r;
        }
    }

    uint32_t term() {
        uint32_t r = unary();
        while (true) {
            if (accept('*')) r = node(Op::Mul, r, unary());
            else if (accept('/')) r = node(Op::Div, r, unary());
            else return r;
        }
    }

    // Unary minus binds weaker than '^': -u^2 == -(u^2); 2^-1 is allowed.
    uint32_t unary() {
        if (accept('-')) return node(Op::Neg, unary());
        if (accept('+')) return unary();
        return power();
    }

    uint32_t power() {
        uint32_t base = primary();
        if (accept('^')) return pow_node(base, unary()); // right associative
        return base;
    }

    uint32_t primary() {
        skip_ws();
        if (m_pos >= m_text.size())
            fail("unexpected end of the expression");
        char c = m_text[m_pos];
        if (std::isdigit((unsigned char) c) || c == '.')
            return number();
        if (std::isalpha((unsigned char) c) || c == '_')
            return identifier();
        if (accept('(')) {
            uint32_t r = expr();
            expect(')', "to close '('");
            return r;
        }
        fail(std::string("unexpected '") + c + "'");
    }

    uint32_t number() {
        const char *begin = m_text.c_str() + m_pos;
        char *end = nullptr;
        double value = std::strtod(begin, &end);
        if (end == begin)
            fail("malformed number");
        m_pos += (size_t) (end - begin);
        return constant(value);
    }

    uint32_t identifier() {
        size_t start = m_pos;
        while (m_pos < m_text.size() &&
               (std::isalnum((unsigned char) m_text[m_pos]) || m_text[m_pos] == '_'))
            ++m_pos;
        std::string name = m_text.substr(start, m_pos - start);

        skip_ws();
        if (m_pos < m_text.size() && m_text[m_pos] == '(') {
            size_t name_pos = start;
            ++m_pos;
            std::vector<uint32_t> args;
            if (!accept(')')) {
                do { args.push_back(expr()); } while (accept(','));
                expect(')', ("to close the arguments of " + name + "()").c_str());
            }
            return call(name, args, name_pos);
        }

        if (name == "u" || name == "v") {
            if (!m_allow_uv) {
                m_pos = start;
                fail("'" + name + "' is not allowed in a constant expression");
            }
            return node(name == "u" ? Op::U : Op::V);
        }
        auto it = m_constants.find(name);
        if (it != m_constants.end())
            return constant(it->second);
        for (size_t k = 0; k < m_parameters.size(); ++k) {
            if (m_parameters[k].first != name) continue;
            if (!m_allow_uv) return constant(m_parameters[k].second);
            Instr in;
            in.op = Op::Param;
            in.k = (int32_t) k;
            return emit(in);
        }
        m_pos = start;
        fail("unknown identifier '" + name +
             "' (use u, v, pi, e, a number, or declare it as a <float> property of the shape)");
    }

    uint32_t call(const std::string &name, const std::vector<uint32_t> &args,
                  size_t name_pos) {
        static const std::map<std::string, std::pair<Op, size_t>> functions = {
            { "sin", { Op::Sin, 1 } },   { "cos", { Op::Cos, 1 } },
            { "tan", { Op::Tan, 1 } },   { "asin", { Op::Asin, 1 } },
            { "acos", { Op::Acos, 1 } }, { "atan", { Op::Atan, 1 } },
            { "atan2", { Op::Atan2, 2 } }, { "sinh", { Op::Sinh, 1 } },
            { "cosh", { Op::Cosh, 1 } }, { "tanh", { Op::Tanh, 1 } },
            { "exp", { Op::Exp, 1 } },   { "log", { Op::Log, 1 } },
            { "sqrt", { Op::Sqrt, 1 } }, { "abs", { Op::Abs, 1 } },
            { "pow", { Op::Pow, 2 } },   { "min", { Op::Min, 2 } },
            { "max", { Op::Max, 2 } }
        };
        auto it = functions.find(name);
        if (it == functions.end()) {
            m_pos = name_pos;
            fail("unknown function '" + name +
                 "' (known: sin cos tan asin acos atan atan2 sinh cosh tanh exp log sqrt abs pow min max)");
        }
        if (args.size() != it->second.second) {
            m_pos = name_pos;
            fail(name + "() takes " + std::to_string(it->second.second) +
                 " argument(s), " + std::to_string(args.size()) + " given");
        }
        if (it->second.first == Op::Pow)
            return pow_node(args[0], args[1]);
        return node(it->second.first, args[0], args.size() > 1 ? args[1] : 0);
    }

    uint32_t constant(double value) {
        Instr in;
        in.op = Op::Const;
        in.c = value;
        return emit(in);
    }

    uint32_t pow_node(uint32_t base, uint32_t exponent) {
        const Instr &e = m_program.code[exponent];
        if (e.op == Op::Const && e.c == std::round(e.c) && std::abs(e.c) <= 64) {
            Instr in;
            in.op = Op::PowInt;
            in.a = base;
            in.k = (int32_t) e.c;
            return fold_or_emit(in);
        }
        return node(Op::Pow, base, exponent);
    }

    uint32_t node(Op op, uint32_t a = 0, uint32_t b = 0) {
        Instr in;
        in.op = op;
        in.a = a;
        in.b = b;
        return fold_or_emit(in);
    }

    static bool is_unary(Op op) {
        return op != Op::Add && op != Op::Sub && op != Op::Mul && op != Op::Div &&
               op != Op::Pow && op != Op::Atan2 && op != Op::Min && op != Op::Max;
    }

    uint32_t fold_or_emit(Instr in) {
        if (in.op == Op::U || in.op == Op::V)
            return emit(in);
        const auto &code = m_program.code;
        bool a_const = code[in.a].op == Op::Const;
        bool b_const = is_unary(in.op) || code[in.b].op == Op::Const;
        if (a_const && b_const) {
            double r = apply_scalar(in.op, code[in.a].c,
                                    is_unary(in.op) ? 0.0 : code[in.b].c, in.k);
            if (!std::isfinite(r))
                fail("this constant subexpression is not finite (" + std::to_string(r) + ")");
            return constant(r);
        }
        return emit(in);
    }

    uint32_t emit(const Instr &in) {
        auto key = std::make_tuple((int) in.op, in.a, in.b, in.k, in.c);
        auto it = m_cse.find(key);
        if (it != m_cse.end())
            return it->second;
        if (m_program.code.size() >= MaxInstructions)
            fail("the surface has more than " + std::to_string(MaxInstructions) +
                 " distinct operations");
        m_program.code.push_back(in);
        uint32_t r = (uint32_t) m_program.code.size() - 1;
        m_cse[key] = r;
        return r;
    }

    static double apply_scalar(Op op, double a, double b, int k) {
        switch (op) {
            case Op::Add: return a + b;
            case Op::Sub: return a - b;
            case Op::Mul: return a * b;
            case Op::Div: return a / b;
            case Op::Neg: return -a;
            case Op::PowInt: return std::pow(a, (double) k);
            case Op::Pow: return std::pow(a, b);
            case Op::Sin: return std::sin(a);
            case Op::Cos: return std::cos(a);
            case Op::Tan: return std::tan(a);
            case Op::Asin: return std::asin(a);
            case Op::Acos: return std::acos(a);
            case Op::Atan: return std::atan(a);
            case Op::Atan2: return std::atan2(a, b);
            case Op::Sinh: return std::sinh(a);
            case Op::Cosh: return std::cosh(a);
            case Op::Tanh: return std::tanh(a);
            case Op::Exp: return std::exp(a);
            case Op::Log: return std::log(a);
            case Op::Sqrt: return std::sqrt(a);
            case Op::Abs: return std::abs(a);
            case Op::Min: return std::min(a, b);
            case Op::Max: return std::max(a, b);
            default: return a;
        }
    }

    std::map<std::string, double> m_constants;
    std::vector<std::pair<std::string, double>> m_parameters;
    std::map<std::tuple<int, uint32_t, uint32_t, int32_t, double>, uint32_t> m_cse;
    Program m_program;
    std::string m_text;
    size_t m_pos = 0;
    bool m_allow_uv = true;
};

// -----------------------------------------------------------------------
//  Jets: a value with its exact partial derivatives in (u, v)
// -----------------------------------------------------------------------

/// Math that works on double and on Dr.Jit arrays alike. `Math` supplies
/// sin, cos, ..., select for the value type.
/// Second derivatives, stored only for Order == 2.
template <typename T, int Order> struct JetSecond { };
template <typename T> struct JetSecond<T, 2> { T uu, uv, vv; };

template <typename T, int Order, typename Math> struct Jet : JetSecond<T, Order> {
    T v, du, dv;           // value and first derivatives

    static Jet constant(const T &c) {
        Jet r;
        r.v = c;
        r.du = r.dv = T(0.0);
        if constexpr (Order == 2) r.uu = r.uv = r.vv = T(0.0);
        return r;
    }

    /// Chain rule for f(a) with f' = f1, f'' = f2.
    static Jet chain(const Jet &a, const T &f, const T &f1, const T &f2) {
        Jet r;
        r.v = f;
        r.du = f1 * a.du;
        r.dv = f1 * a.dv;
        if constexpr (Order == 2) {
            r.uu = f2 * a.du * a.du + f1 * a.uu;
            r.uv = f2 * a.du * a.dv + f1 * a.uv;
            r.vv = f2 * a.dv * a.dv + f1 * a.vv;
        } else {
            (void) f2;
        }
        return r;
    }

    /// Chain rule for f(a, b) with its partials.
    static Jet chain2(const Jet &a, const Jet &b, const T &f, const T &fa,
                      const T &fb, const T &faa, const T &fab, const T &fbb) {
        Jet r;
        r.v = f;
        r.du = fa * a.du + fb * b.du;
        r.dv = fa * a.dv + fb * b.dv;
        if constexpr (Order == 2) {
            r.uu = faa * a.du * a.du + T(2.0) * fab * a.du * b.du + fbb * b.du * b.du +
                   fa * a.uu + fb * b.uu;
            r.uv = faa * a.du * a.dv + fab * (a.du * b.dv + a.dv * b.du) +
                   fbb * b.du * b.dv + fa * a.uv + fb * b.uv;
            r.vv = faa * a.dv * a.dv + T(2.0) * fab * a.dv * b.dv + fbb * b.dv * b.dv +
                   fa * a.vv + fb * b.vv;
        } else {
            (void) faa; (void) fab; (void) fbb;
        }
        return r;
    }
};

/// sincos_fma's numbers: 4 / pi, pi / 4 as two doubles, and the Taylor
/// coefficients of (sin r / r - 1) / r^2 and (cos r - 1) / r^2 in r^2.
namespace sincos_numbers {
inline constexpr double four_over_pi = 0x1.45f306dc9c883p+0, pi4_hi = 0x1.921fb54442d18p-1,
                        pi4_lo = 0x1.1a62633145c07p-55;
inline constexpr double sin[8] = { -0x1.5555555555555p-3, 0x1.1111111111111p-7, -0x1.a01a01a01a01ap-13,
                                   0x1.71de3a556c734p-19, -0x1.ae64567f544e4p-26, 0x1.6124613a86d09p-33,
                                   -0x1.ae7f3e733b81fp-41, 0x1.952c77030ad4ap-49 };
inline constexpr double cos[8] = { -0.5, 0x1.5555555555555p-5, -0x1.6c16c16c16c17p-10,
                                   0x1.a01a01a01a01ap-16, -0x1.27e4fb7789f5cp-22, 0x1.1eed8eff8d898p-29,
                                   -0x1.93974a8c07c9dp-37, 0x1.ae7f3e733b81fp-45 };
} // namespace sincos_numbers

/// k0 + k1 z + ... + k7 z^7 by Estrin's scheme, z2 = z^2, z4 = z2^2.
inline double estrin8(const double (&k)[8], double z, double z2, double z4) {
    return std::fma(std::fma(std::fma(k[7], z, k[6]), z2, std::fma(k[5], z, k[4])), z4,
                    std::fma(std::fma(k[3], z, k[2]), z2, std::fma(k[1], z, k[0])));
}

/**
 * sin x and cos x together, in steps that the compiled formula spells the
 * same in LLVM IR (compiled_formula.h), so that the two agree bit for bit:
 * every sum of a product is one fused multiply-add. The octant j (even) by
 * x's multiple of pi/4, the remainder r = |x| - j pi/4 in two FMA steps (pi/4
 * as two doubles), then the Taylor series of sin r (to r^17) and cos r (to
 * r^16) by Estrin's scheme: the first term left out is under 1e-16 of the
 * result for |r| <= pi/4. Within 2 ulp of the correctly rounded values while
 * j is exact (|x| < 2^52); tests/test_compiled_formula.py measures it.
 */
inline void sincos_fma(double x, double &s, double &c) {
    namespace n = sincos_numbers;
    const double xa = std::abs(x), q = xa * n::four_over_pi;
    // (as LLVM's saturating conversion: NaN to 0)
    const uint64_t j0 = q < 0x1p63 ? (uint64_t) (int64_t) q : q == q ? (uint64_t) INT64_MAX : 0;
    const uint64_t j = (j0 + 1) & ~uint64_t(1);
    const double ny = -(double) (int64_t) j;
    const double r = std::fma(ny, n::pi4_lo, std::fma(ny, n::pi4_hi, xa));
    const double z = r * r, z2 = z * z, z4 = z2 * z2;
    const double sp = std::fma(estrin8(n::sin, z, z2, z4), r * z, r), cp = std::fma(estrin8(n::cos, z, z2, z4), z, 1.0);
    // sin(q pi/2 + r), cos(q pi/2 + r) for the quadrant q = j / 2: a swap
    // and the signs, as bit masks (no branch on the quadrant)
    uint64_t bs, bc, bx;
    std::memcpy(&bs, &sp, 8);
    std::memcpy(&bc, &cp, 8);
    std::memcpy(&bx, &x, 8);
    const uint64_t swap = uint64_t(0) - ((j >> 1) & 1), sign = uint64_t(1) << 63;
    const uint64_t s0 = (bs & ~swap) | (bc & swap), c0 = (bc & ~swap) | (bs & swap);
    const uint64_t s1 = s0 ^ ((j << 61) & sign) ^ (bx & sign), c1 = c0 ^ (((j + 2) << 61) & sign);
    std::memcpy(&s, &s1, 8);
    std::memcpy(&c, &c1, 8);
    if (!(xa < 0x1p52)) s = c = std::numeric_limits<double>::quiet_NaN();  // no angle left in x (or not finite)
}

/// Math on double, for sampling and the per-domain iteration.
struct ScalarMath {
    using T = double;
    static T sin(T x) { return std::sin(x); }
    static T cos(T x) { return std::cos(x); }
    static void sincos(T x, T &s, T &c) { sincos_fma(x, s, c); }
    static T tan(T x) { return std::tan(x); }
    static T asin(T x) { return std::asin(x); }
    static T acos(T x) { return std::acos(x); }
    static T atan(T x) { return std::atan(x); }
    static T atan2(T y, T x) { return std::atan2(y, x); }
    static T sinh(T x) { return std::sinh(x); }
    static T cosh(T x) { return std::cosh(x); }
    static T tanh(T x) { return std::tanh(x); }
    static T exp(T x) { return std::exp(x); }
    static T log(T x) { return std::log(x); }
    static T sqrt(T x) { return std::sqrt(x); }
    static T abs(T x) { return std::abs(x); }
    static T sign(T x) { return x < 0 ? -1.0 : 1.0; }
    static T select_lt(T a, T b, T x, T y) { return a < b ? x : y; }
};

/// x^k by repeated squaring: exact for negative bases, traces to a few
/// multiplications on JIT types.
template <typename T> T pow_int(const T &x, int k) {
    int n = k < 0 ? -k : k;
    T result = T(1.0), base = x;
    while (n) {
        if (n & 1) result = result * base;
        n >>= 1;
        if (n) base = base * base;
    }
    return k < 0 ? T(1.0) / result : result;
}

/// Evaluate the program over jets at (u, v); writes the three outputs.
/// `regs` has room for program.size() jets (caller provides, no allocation).
/// With Pass::WithoutV only the instructions that do not depend on v run (once
/// per row of constant u), with Pass::WithV the others (regs keep the first).
/// `params`, when given, are the parameters on T (the shape's floats, attached
/// when they carry gradients); otherwise program.params.
template <int Order, typename M, typename T>
void evaluate(const Program &program, const T &u, const T &v,
              Jet<T, Order, M> *regs, Jet<T, Order, M> out[3], Pass pass = Pass::All,
              const T *params = nullptr) {
    using J = Jet<T, Order, M>;
    const T zero(0.0), one(1.0), two(2.0);
    /* Threaded dispatch: each instruction jumps to the next one's handler
       itself, so that the branch predictor learns the program's sequence of
       operations (a shared switch mispredicts on most instructions). */
    static void *const handler[] = {
        &&op_Const, &&op_U, &&op_V, &&op_Param, &&op_Add, &&op_Sub, &&op_Mul, &&op_Div,
        &&op_Neg, &&op_PowInt, &&op_Pow, &&op_Sin, &&op_Cos, &&op_Tan, &&op_Asin, &&op_Acos,
        &&op_Atan, &&op_Atan2, &&op_Sinh, &&op_Cosh, &&op_Tanh, &&op_Exp, &&op_Log, &&op_Sqrt,
        &&op_Abs, &&op_Min, &&op_Max, &&op_MulC, &&op_AddC
    };
    static_assert(sizeof(handler) / sizeof(handler[0]) == (size_t) Op::AddC + 1);
    const Instr *code = program.code.data();
    // A scheduled program runs its pass's list; otherwise every instruction
    const std::vector<uint32_t> &sched = program.schedule[(size_t) pass];
    const bool all = program.schedule[0].empty();
    const uint32_t *order = sched.data();
    const size_t n = all ? program.code.size() : sched.size();
    size_t i = 0, j = (size_t) -1;
    const Instr *in_ptr = nullptr;
    J *rp = nullptr;
    const J *ap = nullptr, *bp = nullptr;
#define VECSURF_NEXT                                                                  \
    do {                                                                              \
        if (++j == n) goto done;                                                      \
        i = all ? j : order[j];                                                       \
        in_ptr = code + i;                                                            \
        ap = regs + in_ptr->a;                                                        \
        bp = regs + in_ptr->b;                                                        \
        rp = regs + i;                                                                \
        goto *handler[(size_t) in_ptr->op];                                           \
    } while (0)
// The operands of the instruction being run (named for the handlers below)
#define IN (*in_ptr)
#define A (*ap)
#define B (*bp)
#define R (*rp)
    /* A computed goto leaves a scope without running its destructors (GCC):
       handlers keep their temporaries inside a lambda, or on Dr.Jit types
       every evaluation would leak its variables (and the recorded calls and
       side effects they reference). */
    VECSURF_NEXT;
    {
            op_Const: R = J::constant(T(IN.c)); VECSURF_NEXT;
            op_U:
                R = J::constant(u); R.du = one; VECSURF_NEXT;
            op_V:
                R = J::constant(v); R.dv = one; VECSURF_NEXT;
            op_Param:
                R = J::constant(params ? params[IN.k] : T(program.params[IN.k])); VECSURF_NEXT;
            op_Add:
                R.v = A.v + B.v; R.du = A.du + B.du; R.dv = A.dv + B.dv;
                if constexpr (Order == 2) { R.uu = A.uu + B.uu; R.uv = A.uv + B.uv; R.vv = A.vv + B.vv; }
                VECSURF_NEXT;
            op_Sub:
                R.v = A.v - B.v; R.du = A.du - B.du; R.dv = A.dv - B.dv;
                if constexpr (Order == 2) { R.uu = A.uu - B.uu; R.uv = A.uv - B.uv; R.vv = A.vv - B.vv; }
                VECSURF_NEXT;
            op_MulC: [&] {
                const T c(IN.c);
                R.v = A.v * c; R.du = A.du * c; R.dv = A.dv * c;
                if constexpr (Order == 2) { R.uu = A.uu * c; R.uv = A.uv * c; R.vv = A.vv * c; }
            }();
            VECSURF_NEXT;
            op_AddC: [&] {
                R.v = A.v + T(IN.c); R.du = A.du; R.dv = A.dv;
                if constexpr (Order == 2) { R.uu = A.uu; R.uv = A.uv; R.vv = A.vv; }
            }();
            VECSURF_NEXT;
            op_Neg:
                R.v = -A.v; R.du = -A.du; R.dv = -A.dv;
                if constexpr (Order == 2) { R.uu = -A.uu; R.uv = -A.uv; R.vv = -A.vv; }
                VECSURF_NEXT;
            op_Mul: [&] {
                J t;
                t.v = A.v * B.v;
                t.du = A.du * B.v + A.v * B.du;
                t.dv = A.dv * B.v + A.v * B.dv;
                if constexpr (Order == 2) {
                    t.uu = A.uu * B.v + two * A.du * B.du + A.v * B.uu;
                    t.uv = A.uv * B.v + A.du * B.dv + A.dv * B.du + A.v * B.uv;
                    t.vv = A.vv * B.v + two * A.dv * B.dv + A.v * B.vv;
                }
                R = t;
            }();
            VECSURF_NEXT;
            op_Div: [&] {
                T ib = one / B.v;
                T q = A.v * ib;
                R = J::chain2(A, B, q, ib, -q * ib, zero, -ib * ib, two * q * ib * ib);
            }();
            VECSURF_NEXT;
            op_PowInt: [&] {
                int k = IN.k;
                T f = pow_int(A.v, k);
                T f1 = k == 0 ? zero : T((double) k) * pow_int(A.v, k - 1);
                T f2 = (k == 0 || k == 1) ? zero
                                          : T((double) k * (k - 1)) * pow_int(A.v, k - 2);
                R = J::chain(A, f, f1, f2);
            }();
            VECSURF_NEXT;
            op_Pow: [&] {
                // A^B = exp(B log A), defined for A > 0
                T la = M::log(A.v), f = M::exp(B.v * la);
                T ia = one / A.v;
                T fa = B.v * f * ia, fb = f * la;
                T faa = B.v * (B.v - one) * f * ia * ia;
                T fab = f * ia * (one + B.v * la);
                T fbb = f * la * la;
                R = J::chain2(A, B, f, fa, fb, faa, fab, fbb);
            }();
            VECSURF_NEXT;
            op_Sin:
            op_Cos:
                if (IN.by_partner) VECSURF_NEXT;  // written by its partner already
                [&] {
                    T s, c;
                    M::sincos(A.v, s, c);
                    J js = J::chain(A, s, c, -s), jc = J::chain(A, c, -s, -c);
                    bool is_sin = IN.op == Op::Sin;
                    R = is_sin ? js : jc;
                    if (IN.partner >= 0) regs[IN.partner] = is_sin ? jc : js;
                }();
            VECSURF_NEXT;
            op_Tan: [&] {
                T t = M::tan(A.v), s2 = one + t * t;
                R = J::chain(A, t, s2, two * t * s2);
            }();
            VECSURF_NEXT;
            op_Asin: [&] {
                T q = one / M::sqrt(one - A.v * A.v);
                R = J::chain(A, M::asin(A.v), q, A.v * q * q * q);
            }();
            VECSURF_NEXT;
            op_Acos: [&] {
                T q = one / M::sqrt(one - A.v * A.v);
                R = J::chain(A, M::acos(A.v), -q, -A.v * q * q * q);
            }();
            VECSURF_NEXT;
            op_Atan: [&] {
                T q = one / (one + A.v * A.v);
                R = J::chain(A, M::atan(A.v), q, -two * A.v * q * q);
            }();
            VECSURF_NEXT;
            op_Atan2: [&] {
                // f(y = A, x = B)
                T r2 = A.v * A.v + B.v * B.v, ir2 = one / r2, ir4 = ir2 * ir2;
                R = J::chain2(A, B, M::atan2(A.v, B.v), B.v * ir2, -A.v * ir2,
                              -two * A.v * B.v * ir4, (A.v * A.v - B.v * B.v) * ir4,
                              two * A.v * B.v * ir4);
            }();
            VECSURF_NEXT;
            op_Sinh: [&] {
                T s = M::sinh(A.v), c = M::cosh(A.v);
                R = J::chain(A, s, c, s);
            }();
            VECSURF_NEXT;
            op_Cosh: [&] {
                T s = M::sinh(A.v), c = M::cosh(A.v);
                R = J::chain(A, c, s, c);
            }();
            VECSURF_NEXT;
            op_Tanh: [&] {
                T t = M::tanh(A.v), s2 = one - t * t;
                R = J::chain(A, t, s2, -two * t * s2);
            }();
            VECSURF_NEXT;
            op_Exp: [&] {
                T e = M::exp(A.v);
                R = J::chain(A, e, e, e);
            }();
            VECSURF_NEXT;
            op_Log: [&] {
                T ia = one / A.v;
                R = J::chain(A, M::log(A.v), ia, -ia * ia);
            }();
            VECSURF_NEXT;
            op_Sqrt: [&] {
                T s = M::sqrt(A.v), h = T(0.5) / s;
                R = J::chain(A, s, h, -h / (two * A.v));
            }();
            VECSURF_NEXT;
            op_Abs: [&] {
                T sg = M::sign(A.v);
                R = J::chain(A, M::abs(A.v), sg, zero);
            }();
            VECSURF_NEXT;
            op_Min:
            op_Max: [&] {
                // pick the jet of the smaller (larger) operand, component-wise
                bool is_min = IN.op == Op::Min;
                const T &lhs = is_min ? A.v : B.v, &rhs = is_min ? B.v : A.v;
                J t;
                t.v = M::select_lt(lhs, rhs, A.v, B.v);
                t.du = M::select_lt(lhs, rhs, A.du, B.du);
                t.dv = M::select_lt(lhs, rhs, A.dv, B.dv);
                if constexpr (Order == 2) {
                    t.uu = M::select_lt(lhs, rhs, A.uu, B.uu);
                    t.uv = M::select_lt(lhs, rhs, A.uv, B.uv);
                    t.vv = M::select_lt(lhs, rhs, A.vv, B.vv);
                }
                R = t;
            }();
            VECSURF_NEXT;
    }
done:
#undef in
#undef A
#undef B
#undef R
#undef VECSURF_NEXT
    for (int c = 0; c < 3; ++c)
        out[c] = regs[program.out[c]];
}

} // namespace vecsurf
