/*
    compiled_formula.h -- the expression program as native code.

    The per-domain iteration evaluates F, F_u, F_v about once per ray; the
    interpreter (expression.h) spends most of each evaluation on its dispatch
    and its registers (docs/performance.md). At load time the program's
    first-order evaluation, with the placement by to_world, is written out as
    one straight-line LLVM IR function (derivatives known to be zero or one
    folded away) and compiled by the LLVM that Dr.Jit itself loads, through
    LLVM's C API (opened at run time: nothing to link, no headers). Sine and
    cosine are written out in the interpreter's own steps (sincos_fma), the
    other transcendental functions call the interpreter's, so the two agree
    to rounding; each compiled formula is checked against the interpreter
    before it is used. Without an LLVM >= 16 the interpreter stays.
*/

#pragma once

#include "surfaces/surface.h"

#include <cinttypes>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <dlfcn.h>
#include <limits>
#include <link.h>
#include <mutex>
#include <string>
#include <unordered_map>
#include <utility>

namespace vecsurf {

/**
 * The program's first-order jet evaluation as the text of an LLVM IR
 * function @F(u, v, params, to_world, out). Each register is three SSA
 * values (value, d/du, d/dv), or the literals 0 and 1 where they are known,
 * so that a constant's derivatives cost nothing. The operations and their
 * order are the interpreter's (evaluate<1> in expression.h).
 */
class FormulaWriter {
public:
    explicit FormulaWriter(const Program &p) : m_p(p) { }

    std::string write() {
        const size_t n = m_p.code.size();
        m_r.assign(n, Reg{ Zero, Zero, Zero });
        body = "";
        for (size_t i = 0; i < n; ++i) instruction((uint32_t) i);
        // out = to_world (3 x 4) applied to the point and to the two tangents
        std::string m[12];
        for (int k = 0; k < 12; ++k) m[k] = load("%m", k);
        const Reg &x = m_r[m_p.out[0]], &y = m_r[m_p.out[1]], &z = m_r[m_p.out[2]];
        for (int i = 0; i < 3; ++i) {
            const std::string *row = m + 4 * i;
            store(i, add(add(add(mul(row[0], x.v), mul(row[1], y.v)), mul(row[2], z.v)), row[3]));
            store(3 + i, add(add(mul(row[0], x.du), mul(row[1], y.du)), mul(row[2], z.du)));
            store(6 + i, add(add(mul(row[0], x.dv), mul(row[1], y.dv)), mul(row[2], z.dv)));
        }
        return "declare double @llvm.sqrt.f64(double)\n"
               "declare double @llvm.fabs.f64(double)\n"
               "declare double @llvm.fma.f64(double, double, double)\n"
               "declare i64 @llvm.fptosi.sat.i64.f64(double)\n"
               "define void @F(double %u, double %v, ptr noalias %params, ptr noalias %m, "
               "ptr noalias %out) nounwind {\n" +
               body + "  ret void\n}\n";
    }

private:
    /// sin and cos of x by sincos_fma's steps (expression.h), written out
    /// here (no call, no pass of LLVM's to inline one), so that the compiled
    /// formula's values are the interpreter's bit for bit.
    std::pair<std::string, std::string> sincos(const std::string &x) {
        auto fma = [&](const std::string &a, const std::string &b, const std::string &c) {
            return emit("call double @llvm.fma.f64(double " + a + ", double " + b + ", double " + c + ")");
        };
        namespace n = sincos_numbers;
        const std::string xa = intrinsic("fabs", x), q = emit("fmul double " + xa + ", " + num(n::four_over_pi));
        const std::string j0 = emit("call i64 @llvm.fptosi.sat.i64.f64(double " + q + ")");
        const std::string j = emit("and i64 " + emit("add i64 " + j0 + ", 1") + ", -2");
        const std::string ny = emit("fneg double " + emit("sitofp i64 " + j + " to double"));
        const std::string r = fma(ny, num(n::pi4_lo), fma(ny, num(n::pi4_hi), xa));
        const std::string z = emit("fmul double " + r + ", " + r), z2 = emit("fmul double " + z + ", " + z),
                          z4 = emit("fmul double " + z2 + ", " + z2);
        auto estrin8 = [&](const double (&k)[8]) {  // as vecsurf::estrin8
            std::string p[4];
            for (int i = 0; i < 4; ++i) p[i] = fma(num(k[2 * i + 1]), z, num(k[2 * i]));
            return fma(fma(p[3], z2, p[2]), z4, fma(p[1], z2, p[0]));
        };
        const std::string sp = fma(estrin8(n::sin), emit("fmul double " + r + ", " + z), r),
                          cp = fma(estrin8(n::cos), z, One);
        // The quadrant q = j / 2: swapped where odd, then the signs' bits
        const std::string swap = emit("icmp ne i64 " + emit("and i64 " + j + ", 2") + ", 0");
        const std::string s0 = emit("select i1 " + swap + ", double " + cp + ", double " + sp),
                          c0 = emit("select i1 " + swap + ", double " + sp + ", double " + cp);
        const std::string sign = "-9223372036854775808";
        const std::string ms = emit("and i64 " + emit("xor i64 " + emit("shl i64 " + j + ", 61") + ", " +
                                                      emit("bitcast double " + x + " to i64")) + ", " + sign);
        const std::string mc = emit("and i64 " + emit("shl i64 " + emit("add i64 " + j + ", 2") + ", 61") + ", " + sign);
        const std::string s1 = emit("bitcast i64 " + emit("xor i64 " + emit("bitcast double " + s0 + " to i64") + ", " + ms) + " to double"),
                          c1 = emit("bitcast i64 " + emit("xor i64 " + emit("bitcast double " + c0 + " to i64") + ", " + mc) + " to double");
        // No angle left in x (or not finite): NaN
        const std::string ok = emit("fcmp olt double " + xa + ", " + num(0x1p52)), nan = num(std::numeric_limits<double>::quiet_NaN());
        return { emit("select i1 " + ok + ", double " + s1 + ", double " + nan),
                 emit("select i1 " + ok + ", double " + c1 + ", double " + nan) };
    }

    struct Reg { std::string v, du, dv; };
    static inline const std::string Zero = "0.0", One = "1.0";

    std::string fresh() { return "%t" + std::to_string(m_tmp++); }
    std::string emit(const std::string &rhs) {
        std::string r = fresh();
        body += "  " + r + " = " + rhs + "\n";
        return r;
    }
    static std::string num(double c) {
        uint64_t bits;
        std::memcpy(&bits, &c, sizeof(bits));
        char buf[32];
        std::snprintf(buf, sizeof(buf), "0x%016" PRIX64, bits);
        return buf;
    }
    // Arithmetic with the literals folded: x * 0 = 0, x * 1 = x, x + 0 = x
    // (the interpreter's values wherever they are finite)
    std::string add(const std::string &a, const std::string &b) {
        if (a == Zero) return b;
        if (b == Zero) return a;
        return emit("fadd contract double " + a + ", " + b);
    }
    std::string sub(const std::string &a, const std::string &b) {
        if (b == Zero) return a;
        if (a == Zero) return neg(b);
        return emit("fsub contract double " + a + ", " + b);
    }
    std::string mul(const std::string &a, const std::string &b) {
        if (a == Zero || b == Zero) return Zero;
        if (a == One) return b;
        if (b == One) return a;
        return emit("fmul contract double " + a + ", " + b);
    }
    std::string div(const std::string &a, const std::string &b) { return emit("fdiv double " + a + ", " + b); }
    std::string neg(const std::string &a) {
        if (a == Zero) return Zero;
        return emit("fneg double " + a);
    }
    std::string lt(const std::string &a, const std::string &b) { return emit("fcmp olt double " + a + ", " + b); }
    std::string select(const std::string &c, const std::string &a, const std::string &b) {
        if (a == b) return a;
        return emit("select i1 " + c + ", double " + a + ", double " + b);
    }
    template <typename Fn> std::string call(Fn fn, const std::string &a) {
        return emit("call double inttoptr (i64 " + std::to_string((uintptr_t) fn) + " to ptr)(double " + a + ")");
    }
    template <typename Fn> std::string call(Fn fn, const std::string &a, const std::string &b) {
        return emit("call double inttoptr (i64 " + std::to_string((uintptr_t) fn) + " to ptr)(double " + a +
                    ", double " + b + ")");
    }
    std::string intrinsic(const char *name, const std::string &a) {
        return emit(std::string("call double @llvm.") + name + ".f64(double " + a + ")");
    }
    std::string load(const char *ptr, int k) {
        std::string q = emit("getelementptr inbounds double, ptr " + std::string(ptr) + ", i64 " + std::to_string(k));
        return emit("load double, ptr " + q);
    }
    void store(int k, const std::string &value) {
        std::string q = emit("getelementptr inbounds double, ptr %out, i64 " + std::to_string(k));
        body += "  store double " + value + ", ptr " + q + "\n";
    }
    /// x^k by the interpreter's repeated squaring (pow_int)
    std::string pow_int(const std::string &x, int k) {
        int n = k < 0 ? -k : k;
        std::string result = One, base = x;
        while (n) {
            if (n & 1) result = mul(result, base);
            n >>= 1;
            if (n) base = mul(base, base);
        }
        return k < 0 ? div(One, result) : result;
    }
    /// f(a) with f' = f1: the jet of the result
    Reg chain(const Reg &a, const std::string &f, const std::string &f1) {
        return { f, mul(f1, a.du), mul(f1, a.dv) };
    }
    Reg chain2(const Reg &a, const Reg &b, const std::string &f, const std::string &fa, const std::string &fb) {
        return { f, add(mul(fa, a.du), mul(fb, b.du)), add(mul(fa, a.dv), mul(fb, b.dv)) };
    }

    void instruction(uint32_t i) {
        const Instr &in = m_p.code[i];
        if (in.by_partner) return;  // its partner writes it
        const Reg A = m_r[in.a], B = m_r[in.b];
        Reg &R = m_r[i];
        switch (in.op) {
            case Op::Const: R = { num(in.c), Zero, Zero }; break;
            case Op::U: R = { "%u", One, Zero }; break;
            case Op::V: R = { "%v", Zero, One }; break;
            case Op::Param: R = { load("%params", in.k), Zero, Zero }; break;
            case Op::Add: R = { add(A.v, B.v), add(A.du, B.du), add(A.dv, B.dv) }; break;
            case Op::Sub: R = { sub(A.v, B.v), sub(A.du, B.du), sub(A.dv, B.dv) }; break;
            case Op::MulC: {
                std::string c = num(in.c);
                R = { mul(A.v, c), mul(A.du, c), mul(A.dv, c) };
                break;
            }
            case Op::AddC: R = { add(A.v, num(in.c)), A.du, A.dv }; break;
            case Op::Neg: R = { neg(A.v), neg(A.du), neg(A.dv) }; break;
            case Op::Mul:
                R = { mul(A.v, B.v), add(mul(A.du, B.v), mul(A.v, B.du)), add(mul(A.dv, B.v), mul(A.v, B.dv)) };
                break;
            case Op::Div: {
                std::string ib = div(One, B.v), q = mul(A.v, ib);
                R = chain2(A, B, q, ib, mul(neg(q), ib));
                break;
            }
            case Op::PowInt: {
                const int k = in.k;
                std::string f1 = k == 0 ? Zero : mul(num((double) k), pow_int(A.v, k - 1));
                R = chain(A, pow_int(A.v, k), f1);
                break;
            }
            case Op::Pow: {
                std::string la = call(&ScalarMath::log, A.v), f = call(&ScalarMath::exp, mul(B.v, la));
                std::string ia = div(One, A.v);
                R = chain2(A, B, f, mul(mul(B.v, f), ia), mul(f, la));
                break;
            }
            case Op::Sin:
            case Op::Cos: {
                const auto [s, c] = sincos(A.v);
                Reg js = chain(A, s, c), jc = chain(A, c, neg(s));
                const bool is_sin = in.op == Op::Sin;
                R = is_sin ? js : jc;
                if (in.partner >= 0) m_r[(size_t) in.partner] = is_sin ? jc : js;
                break;
            }
            case Op::Tan: {
                std::string t = call(&ScalarMath::tan, A.v);
                R = chain(A, t, add(One, mul(t, t)));
                break;
            }
            case Op::Asin:
            case Op::Acos: {
                std::string q = div(One, intrinsic("sqrt", sub(One, mul(A.v, A.v))));
                R = in.op == Op::Asin ? chain(A, call(&ScalarMath::asin, A.v), q)
                                      : chain(A, call(&ScalarMath::acos, A.v), neg(q));
                break;
            }
            case Op::Atan: R = chain(A, call(&ScalarMath::atan, A.v), div(One, add(One, mul(A.v, A.v)))); break;
            case Op::Atan2: {
                std::string ir2 = div(One, add(mul(A.v, A.v), mul(B.v, B.v)));
                R = chain2(A, B, call(&ScalarMath::atan2, A.v, B.v), mul(B.v, ir2), mul(neg(A.v), ir2));
                break;
            }
            case Op::Sinh: R = chain(A, call(&ScalarMath::sinh, A.v), call(&ScalarMath::cosh, A.v)); break;
            case Op::Cosh: R = chain(A, call(&ScalarMath::cosh, A.v), call(&ScalarMath::sinh, A.v)); break;
            case Op::Tanh: {
                std::string t = call(&ScalarMath::tanh, A.v);
                R = chain(A, t, sub(One, mul(t, t)));
                break;
            }
            case Op::Exp: {
                std::string e = call(&ScalarMath::exp, A.v);
                R = chain(A, e, e);
                break;
            }
            case Op::Log: R = chain(A, call(&ScalarMath::log, A.v), div(One, A.v)); break;
            case Op::Sqrt: {
                std::string s = intrinsic("sqrt", A.v);
                R = chain(A, s, div(num(0.5), s));
                break;
            }
            case Op::Abs: {
                std::string sg = select(lt(A.v, Zero), num(-1.0), One);
                R = chain(A, intrinsic("fabs", A.v), sg);
                break;
            }
            case Op::Min:
            case Op::Max: {
                const bool is_min = in.op == Op::Min;
                std::string c = is_min ? lt(A.v, B.v) : lt(B.v, A.v);
                R = { select(c, A.v, B.v), select(c, A.du, B.du), select(c, A.dv, B.dv) };
                break;
            }
        }
    }

    const Program &m_p;
    std::vector<Reg> m_r;
    std::string body;
    int m_tmp = 0;
};

/**
 * LLVM's ORC JIT through its C API, opened at run time: the library Dr.Jit
 * has loaded (or DRJIT_LIBLLVM_PATH, or the usual names). One JIT for the
 * process, never torn down (its code outlives every shape; LLVM's own static
 * destructors run at exit). Formulas of the same text share their code.
 */
class FormulaCompiler {
public:
    static FormulaCompiler &get() {
        static FormulaCompiler *c = new FormulaCompiler();
        return *c;
    }

    /// Native code for p, or null (then `why` says why).
    Program::Native compile(const Program &p, std::string *why) {
        std::lock_guard<std::mutex> guard(m_lock);
        if (!m_jit) {
            *why = m_status;
            return nullptr;
        }
        std::string ir = FormulaWriter(p).write();
        if (auto it = m_cache.find(ir); it != m_cache.end()) return it->second;
        std::string name = "vecsurf_formula_" + std::to_string(m_cache.size());
        std::string text = ir;
        text.replace(text.find("@F("), 2, "@" + name);
        void *ctx = m_tsc_context(m_tsc);
        void *buf = m_buffer(text.data(), text.size(), name.c_str());
        void *module = nullptr;
        char *message = nullptr;
        if (m_parse(ctx, buf, &module, &message)) {  // takes the buffer
            *why = std::string("LLVM rejected the formula's IR: ") + (message ? message : "");
            if (message) m_dispose_message(message);
            return nullptr;
        }
        void *tsm = m_tsm(module, m_tsc);
        if (!ok(m_add(m_jit, m_dylib(m_jit), tsm), "adding the formula's module", why)) return nullptr;
        uint64_t address = 0;
        if (!ok(m_lookup(m_jit, &address, name.c_str()), "compiling the formula", why)) return nullptr;
        auto fn = (Program::Native) (uintptr_t) address;
        m_cache.emplace(std::move(ir), fn);
        return fn;
    }

    /// Which LLVM compiles, or why none does (set once, when first asked for).
    const std::string &status() const { return m_status; }
    /// An LLVM was found and its JIT made.
    bool available() const { return m_jit != nullptr; }

private:
    FormulaCompiler() { open(); }

    template <typename F> bool sym(F &f, const char *name) {
        f = (F) dlsym(m_lib, name);
        if (!f) m_status = std::string("the LLVM library has no ") + name;
        return f != nullptr;
    }

    bool ok(void *error, const char *what, std::string *why) {
        if (!error) return true;
        char *message = m_error_message(error);
        *why = std::string("LLVM failed ") + what + ": " + (message ? message : "");
        if (message) m_dispose_error_message(message);
        return false;
    }

    /// The libLLVM already in the process, if any.
    static std::string loaded_llvm() {
        std::string found;
        dl_iterate_phdr(
            [](dl_phdr_info *info, size_t, void *data) -> int {
                if (info->dlpi_name && std::strstr(info->dlpi_name, "libLLVM")) {
                    *(std::string *) data = info->dlpi_name;
                    return 1;
                }
                return 0;
            },
            &found);
        return found;
    }

    void open() {
        std::vector<std::string> names;
        if (const char *p = std::getenv("DRJIT_LIBLLVM_PATH")) names.push_back(p);
        if (std::string p = loaded_llvm(); !p.empty()) names.push_back(p);
        for (int v = 22; v >= 16; --v) {
            names.push_back("libLLVM-" + std::to_string(v) + ".so");
            names.push_back("libLLVM.so." + std::to_string(v) + ".1");
            names.push_back("/usr/lib/llvm-" + std::to_string(v) + "/lib/libLLVM.so");
        }
        names.push_back("libLLVM.so");
        for (const std::string &n : names) {
            void *lib = dlopen(n.c_str(), RTLD_LAZY | RTLD_LOCAL);
            if (!lib) continue;
            void (*version)(unsigned *, unsigned *, unsigned *) = nullptr;
            version = (decltype(version)) dlsym(lib, "LLVMGetVersion");
            unsigned major = 0, minor = 0, patch = 0;
            if (version) version(&major, &minor, &patch);
            if (major >= 16) {
                m_lib = lib;
                m_version = std::to_string(major) + "." + std::to_string(minor) + "." + std::to_string(patch);
                break;
            }
            dlclose(lib);
        }
        if (!m_lib) {
            m_status = "no LLVM 16 or newer found (set DRJIT_LIBLLVM_PATH)";
            return;
        }
        void (*init[4])() = { nullptr, nullptr, nullptr, nullptr };
        const char *inits[4] = { "LLVMInitializeX86TargetInfo", "LLVMInitializeX86Target",
                                 "LLVMInitializeX86TargetMC", "LLVMInitializeX86AsmPrinter" };
        for (int k = 0; k < 4; ++k)
            if (!sym(init[k], inits[k])) return;
        if (!(sym(m_create_jit, "LLVMOrcCreateLLJIT") && sym(m_create_tsc, "LLVMOrcCreateNewThreadSafeContext") &&
              sym(m_tsc_context, "LLVMOrcThreadSafeContextGetContext") &&
              sym(m_buffer, "LLVMCreateMemoryBufferWithMemoryRangeCopy") && sym(m_parse, "LLVMParseIRInContext") &&
              sym(m_tsm, "LLVMOrcCreateNewThreadSafeModule") && sym(m_dylib, "LLVMOrcLLJITGetMainJITDylib") &&
              sym(m_add, "LLVMOrcLLJITAddLLVMIRModule") && sym(m_lookup, "LLVMOrcLLJITLookup") &&
              sym(m_error_message, "LLVMGetErrorMessage") && sym(m_dispose_error_message, "LLVMDisposeErrorMessage") &&
              sym(m_dispose_message, "LLVMDisposeMessage")))
            return;
        for (auto f : init) f();
        void *jit = nullptr;
        if (!ok(m_create_jit(&jit, nullptr), "creating a JIT", &m_status)) return;
        m_tsc = m_create_tsc();
        m_jit = jit;
        m_status = "compiled by LLVM " + m_version;
    }

    std::mutex m_lock;
    void *m_lib = nullptr, *m_jit = nullptr, *m_tsc = nullptr;
    std::string m_version, m_status;
    std::unordered_map<std::string, Program::Native> m_cache;
    // LLVM's C API (LLVMErrorRef and the other references are opaque pointers)
    void *(*m_create_jit)(void **, void *) = nullptr;
    void *(*m_create_tsc)() = nullptr;
    void *(*m_tsc_context)(void *) = nullptr;
    void *(*m_buffer)(const char *, size_t, const char *) = nullptr;
    int (*m_parse)(void *, void *, void **, char **) = nullptr;
    void *(*m_tsm)(void *, void *) = nullptr;
    void *(*m_dylib)(void *) = nullptr;
    void *(*m_add)(void *, void *, void *) = nullptr;
    void *(*m_lookup)(void *, uint64_t *, const char *) = nullptr;
    char *(*m_error_message)(void *) = nullptr;
    void (*m_dispose_error_message)(char *) = nullptr;
    void (*m_dispose_message)(char *) = nullptr;
};

/**
 * Compile surface s's formula (an expression surface), checked against the
 * interpreter at points spread over its ranges: kept only where each of the
 * nine numbers the interpreter gives is matched to 1e-9 of the extent of the
 * surface's linearization over the ranges. Returns whether s now runs natively;
 * `why` says what kept the interpreter.
 */
inline bool compile_formula(Surface &s, std::string *why = nullptr) {
    s.program.native = nullptr;
    if (s.is_patch) return false;
    FormulaCompiler &c = FormulaCompiler::get();
    std::string failure;
    Program::Native fn = c.compile(s.program, &failure);
    if (!fn) {
        if (why) *why = failure;
        return false;
    }
    // Compared as Surface::eval places them (through an identity: a NaN in one
    // coordinate reaches the others, in both)
    Surface plain = s;
    plain.program.native = nullptr;
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 4; ++c) plain.to_world[r][c] = r == c ? 1.0 : 0.0;
    plain.wrap_u = plain.wrap_v = false;
    for (int k = 0; k < 25; ++k) {
        const double a = (k * 0.618033988749895) - std::floor(k * 0.618033988749895),
                     b = (k * 0.754877666246693) - std::floor(k * 0.754877666246693);
        const double u = s.u_min + a * (s.u_max - s.u_min), v = s.v_min + b * (s.v_max - s.v_min);
        const SurfacePoint e = plain.eval(u, v);
        double native[9];
        fn(u, v, s.program.params.data(), &plain.to_world[0][0], native);
        /* The tolerance: 1e-9 of the extent the linearization spans over the
           ranges (the size of F, F_u du, F_v dv), per unit of each parameter
           for the derivatives: a derivative that is rounding noise (u * (v / v)
           - u) may differ in every digit, a wrong one by its whole size */
        const double ru = s.u_max - s.u_min, rv = s.v_max - s.v_min;
        auto size = [](const Vec3 &x) {
            double m = 0;
            for (int c = 0; c < 3; ++c) m = std::max(m, std::abs(x[c]));  // NaN: skipped
            return m;
        };
        const double extent = size(e.p) + size(e.fu) * ru + size(e.fv) * rv;
        const Vec3 *groups[3] = { &e.p, &e.fu, &e.fv };
        const double tolerance[3] = { 1e-9 * extent, 1e-9 * extent / ru, 1e-9 * extent / rv };
        for (int g = 0; g < 3; ++g) {
            const Vec3 &x = *groups[g];
            for (int c = 0; c < 3; ++c) {
                const double y = native[3 * g + c];
                // Where the interpreter has no number (0 * inf at a pole, a NaN) the
                // compiled code may have one: a derivative it knows to be zero
                const bool agree = !std::isfinite(x[c]) || std::abs(x[c] - y) <= tolerance[g];
                if (!agree) {
                    if (why) *why = "the compiled formula disagreed with the interpreter at (" + std::to_string(u) +
                                    ", " + std::to_string(v) + ")";
                    return false;
                }
            }
        }
    }
    s.program.native = fn;
    if (why) *why = c.status();
    return true;
}

} // namespace vecsurf
