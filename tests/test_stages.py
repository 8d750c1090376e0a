"""`python -m vecsurf bench --stages`: perf's samples sorted into a frame's stages."""

import os
import shutil
import subprocess

import pytest

from vecsurf import stages

# Lines of a real `perf report -F sample,dso,sym -t TAB` of a vector sphere's frames
REPORT = """\
 250        \t[JIT] tid 15686                           \t[.] 0x00007ff6600082ed
 5230       \tvectorsurface.so                          \t[.] vecsurf::TreeTraversal::intersect
 4100       \tvectorsurface.so                          \t[.] vecsurf::evaluate<1, vecsurf::ScalarMath, double>
 2800       \tvectorsurface.so                          \t[.] vecsurf::RectCertificate::plane_bound
 330        \tvectorsurface.so                          \t[.] mitsuba::VectorSurface<drjit::DiffArray<(JitBackend)2, float> >::ray_intersect_preliminary_packet
 1660       \tlibembree3.so                             \t[.] embree::avx2::BVHNIntersectorKHybrid<8, 8, 1, false>::occluded
 130        \tsphere.so                                 \t[.] mitsuba::Sphere<drjit::DiffArray<(JitBackend)2, float> >::ray_intersect_preliminary_impl
 96         \tlibmitsuba.so                             \t[.] mitsuba::Scene<drjit::DiffArray<(JitBackend)2, float> >::ray_intersect
 327        \t[kernel.kallsyms]                         \t[k] clear_page_erms
 409        \tlibnanothread.so                          \t[.] TaskQueue::pop
# a comment line perf prints
"""


def test_samples_go_to_their_stage():
    s = stages.parse_report(REPORT)
    assert s == {"walk": 5230 + 330, "iteration": 4100 + 2800, "shape callback": 130, "embree": 1660,
                 "kernel": 250, "rest": 96 + 327 + 409}


def _perf_usable():
    perf = shutil.which("perf")
    if perf is None:
        return False
    return subprocess.run([perf, "stat", "-e", "task-clock", "true"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _perf_usable(), reason="needs Linux perf")
def test_a_frame_is_split_where_its_cpu_time_went(variant_llvm):
    """The vector sphere's frames spend much of their CPU time in its walk
    and iteration, the built-in sphere's none there and some in its own
    callback; each frame's stages add up to its CPU time (at least a third
    of a thread busy, at most every core; perf also counts the threads that
    run in the half second before the frames)."""
    import mitsuba as mi

    from vecsurf.bench import SPHERE, scene_with

    perf = stages.perf_binary()
    vec, wall_v = stages.profile(scene_with(SPHERE, 128, 8), 3, perf)
    ref, wall_r = stages.profile(scene_with({"type": "sphere"}, 128, 8), 3, perf)
    # (a stray sample of another test's shape being freed is allowed for)
    total_v, total_r = sum(vec.values()), sum(ref.values())
    assert vec["walk"] + vec["iteration"] > 0.3 * total_v and vec["shape callback"] < 0.01 * total_v
    assert ref["walk"] + ref["iteration"] < 0.01 * total_r and ref["shape callback"] > 0
    assert vec["kernel"] > 0 and ref["kernel"] > 0
    # Above: the machine's cores over the frame and the half second perf
    # records before the frames, spread over them (other threads run then too)
    cores = os.cpu_count() or 2
    for cost, wall in ((vec, wall_v), (ref, wall_r)):
        assert 0.3 * wall <= sum(cost.values()) <= cores * (wall + 0.5 / 3), (cost, wall)
