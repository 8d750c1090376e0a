/*
    hit_encoding.h -- how a hit's surface and (u, v) travel from the
    preliminary intersection to compute_surface_interaction. Mitsuba's Embree
    glue keeps only the two floats of prim_uv (the primitive index is the
    primitive Embree called, and the whole figure is one primitive), so both
    carry a fixed-point parameter, s = (u - u_min) / (u_max - u_min) in
    [0, 1], and half of the surface's index in their top bits.

    Every encoded value is a positive, normal, finite float (exponent bits
    01xxxxxx): nothing on the way can flush, canonicalize or trap on it.
*/

#pragma once

#include <drjit/array.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>

namespace vecsurf {

class HitEncoding {
public:
    /// Bits below the fixed exponent prefix 001 (sign 0, exponent 01......).
    static constexpr int PayloadBits = 29;
    static constexpr uint32_t Prefix = 1u << PayloadBits;

    explicit HitEncoding(size_t surfaces) {
        int b = 0;
        while (b < 32 && (uint64_t(1) << b) < (uint64_t) surfaces) ++b;
        if (b > 20)
            throw std::runtime_error("a figure may hold at most 2^20 surfaces");
        m_bits[0] = (b + 1) / 2;
        m_bits[1] = b / 2;
    }

    /// The two floats for `surface` and the parameters s_u, s_v in [0, 1].
    void encode(uint32_t surface, double su, double sv, float out[2]) const {
        uint32_t hi[2] = { surface >> m_bits[1], surface & ((1u << m_bits[1]) - 1) };
        double s[2] = { su, sv };
        for (int k = 0; k < 2; ++k) {
            int n = PayloadBits - m_bits[k];
            double scale = (double) ((1u << n) - 1);
            double x = std::fmin(std::fmax(s[k], 0.0), 1.0) * scale;
            uint32_t bits = Prefix | (hi[k] << n) | (uint32_t) std::lround(x);
            std::memcpy(&out[k], &bits, sizeof(float));
        }
    }

    /// The surface and s_u, s_v from prim_uv (any Dr.Jit float type).
    template <typename Float>
    void decode(const Float &x, const Float &y, dr::uint32_array_t<Float> &surface, Float &su,
                Float &sv) const {
        using UInt32 = dr::uint32_array_t<Float>;
        UInt32 part[2];
        Float s[2];
        const Float *in[2] = { &x, &y };
        for (int k = 0; k < 2; ++k) {
            int n = PayloadBits - m_bits[k];
            UInt32 bits = dr::reinterpret_array<UInt32>(*in[k]) & (Prefix - 1);
            part[k] = bits >> n;
            s[k] = Float(bits & ((1u << n) - 1)) * (float) (1.0 / (double) ((1u << n) - 1));
        }
        surface = (part[0] << m_bits[1]) | part[1];
        su = s[0];
        sv = s[1];
    }

private:
    int m_bits[2];  ///< bits of the surface index carried by each float
};

} // namespace vecsurf
