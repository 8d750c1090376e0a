/*
    The Mitsuba 3.9.1 wheel ships <mitsuba/core/struct.h>, which includes
    <struct-jit/struct-jit.h>, but not that header. <mitsuba/render/mesh.h>
    includes struct.h without using any of it, so `vectormesh` only needs
    struct.h to compile: this file declares the three names struct.h itself
    mentions. Nothing here describes data, so no layout or ABI depends on it.
    The include path lists the wheel's headers first: a wheel that ships the
    real header uses it instead.
*/

#pragma once

#include <cstdint>

namespace struct_jit {

/// The element types struct.h refers to (it names Float16 only).
enum class Type : uint8_t { Int8, UInt8, Int16, UInt16, Int32, UInt32, Int64, UInt64,
                            Float16, Float32, Float64, Invalid };

template <typename T> struct type_id { static constexpr Type value = Type::Invalid; };

template <typename T> constexpr Type type_v = type_id<T>::value;

} // namespace struct_jit
