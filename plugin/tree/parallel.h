/*
    parallel.h -- the tree builder's one loop over threads.
*/

#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <functional>
#include <thread>
#include <vector>

namespace vecsurf {

/// Threads to use: `requested`, or all hardware threads for 0.
inline int thread_count(int requested) {
    int n = requested > 0 ? requested : (int) std::thread::hardware_concurrency();
    return std::max(1, n);
}

/// body(begin, end) over [0, count) in chunks taken by the threads as they
/// become free (the work per item varies: leaves differ in size).
inline void parallel_for(uint32_t count, int threads,
                         const std::function<void(uint32_t, uint32_t)> &body) {
    int n = std::min<int>(thread_count(threads), (int) std::max<uint32_t>(1, count / 16));
    if (n <= 1) {
        body(0, count);
        return;
    }
    uint32_t chunk = std::max<uint32_t>(1, count / (uint32_t) (n * 32));
    std::atomic<uint32_t> next{ 0 };
    auto work = [&] {
        for (uint32_t b; (b = next.fetch_add(chunk)) < count;)
            body(b, std::min(count, b + chunk));
    };
    std::vector<std::thread> workers;
    for (int i = 1; i < n; ++i) workers.emplace_back(work);
    work();
    for (auto &w : workers) w.join();
}

} // namespace vecsurf
