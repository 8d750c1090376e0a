"""tools/wavefront.py: the walk and Newton as one Dr.Jit kernel find the
callback's hits on the bench's rays (docs/performance.md, "The wavefront
route, measured"). Skipped when tools/replay.cpp cannot be built."""

from __future__ import annotations

import importlib.util
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def load_tool():
    spec = importlib.util.spec_from_file_location("_wavefront", ROOT / "tools" / "wavefront.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_wavefront_kernel_agrees_with_the_callback(tmp_path):
    pytest.importorskip("drjit")
    W = load_tool()
    try:
        binary = W.checkout_bench().replay_binary()
    except (subprocess.CalledProcessError, OSError) as e:
        pytest.skip(f"tools/replay.cpp does not build here: {e}")
    if binary is None:
        pytest.skip("tools/replay.cpp needs a checkout with cmake and ninja")
    path = tmp_path / "torus.bin"
    subprocess.run([str(binary), "torus", "1", "--dump", str(path)], check=True, capture_output=True)
    dump = W.load_dump(path)
    kernel = W.Kernel(dump)
    order = np.argsort(dump["ray_kind"], kind="stable")
    t = np.empty(len(order))
    t[order] = kernel.trace(*kernel.rays(dump, order))[0].numpy()
    any_hit = dump["ray_any_hit"].astype(bool)
    rows = W.agreement(t, dump["callback_t"], any_hit, dump["ray_kind"])
    rays, differ, both, other, dt = rows["all rays"]
    assert rays == len(t) > 200_000
    # Hit or miss as the callback says (all 228 887 when measured)
    assert differ <= 1e-4 * rays, rows
    # The closest hits: the callback's root to 1e-8, but where Newton from the
    # seed found another root (no certificate: 21 of 29 093 when measured)
    assert both > 25_000 and other <= 2e-3 * both, rows
    assert dt <= 1e-7, rows
    # The walk's own count: the kernel did walk the tree
    _, (nodes, leaves, _) = kernel.trace(*kernel.rays(dump, order), count=True)
    assert 3.0 < nodes.numpy().mean() < 6.0 and 1.0 < leaves.numpy().mean() < 2.0
