"""`python -m vecsurf fit --quick`: the worked inverse-rendering example
converges, and writes what it says it writes.

Two quick fits (50 iterations, two cameras at 32 x 32): one through
`vecsurf.fit.fit`, one through the command line in a fresh process. Each must
end with R, r and the translation within 1% of the truth (|R - R*| / R*,
|r - r*| / r*, |t - t*| / R*; measured: 0.01% to 0.4% over several seeds) and
a loss at least 10 times below the start's (measured: 15 to 20 times, the
rest is the noise of the 32-spp images). 34 s in all on 2 cores with nothing
else running; no timing is asserted.
"""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

import mitsuba as mi

from vecsurf import cli, fit

#: The loss must fall at least this much (the mean of the last 5 iterations').
LOSS_FACTOR = 10


def read_png(path):
    return np.array(mi.Bitmap(str(path)), dtype=np.float64)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    mi.set_variant("llvm_ad_rgb")
    result = fit.fit(quick=True, progress=False)
    out = tmp_path_factory.mktemp("fit")
    return result, fit.write_outputs(result, out)


def test_function_converges(quick):
    result, _ = quick
    assert set(result.errors) == {"R", "r", "translation"}
    for key, err in result.errors.items():
        assert err <= 0.01, f"{key}: {result.final[key]} vs {result.truth[key]} ({100 * err:.2f}%)"
    assert result.converged
    assert result.settled() is not None
    assert len(result.history["loss"]) == fit.QUICK["iterations"]
    # the start is 20% off as documented
    start = fit.errors(result.start)
    assert start["R"] == pytest.approx(0.2) and start["r"] == pytest.approx(0.2)
    assert start["translation"] == pytest.approx(0.2)


def test_function_loss_falls(quick):
    result, _ = quick
    loss = np.array(result.history["loss"])
    assert np.all(np.isfinite(loss))
    assert np.mean(loss[-5:]) * LOSS_FACTOR <= loss[0]
    # and it ends at the noise of the images at the true values
    assert np.mean(loss[-5:]) <= 1.5 * result.noise_floor


def test_function_writes_images(quick):
    result, paths = quick
    res = fit.QUICK["res"]
    for key in ("plot", "reference", "before", "after", "exr", "history", "json"):
        assert paths[key].is_file() and paths[key].stat().st_size > 0, key
    images = {k: read_png(paths[k]) for k in ("reference", "before", "after")}
    for k, img in images.items():
        assert img.shape == (res, 2 * res, 3), k  # both cameras side by side
        assert img.std() > 10, k  # a torus on the sky, not a flat image
    # the end looks like the reference, the start does not
    far = np.mean((images["before"] - images["reference"]) ** 2)
    near = np.mean((images["after"] - images["reference"]) ** 2)
    assert near * 10 <= far
    exr = np.array(mi.Bitmap(str(paths["exr"])))
    assert exr.shape == (res, 2 * res, 3) and np.all(np.isfinite(exr))
    assert np.allclose(exr, fit.side_by_side(result.reference))
    plot = mi.Bitmap(str(paths["plot"]))
    assert plot.width() > 400 and plot.height() > 200
    lines = paths["history"].read_text().splitlines()
    assert len(lines) == 1 + fit.QUICK["iterations"]


def test_command_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "vecsurf", "fit", "--quick", "--no-progress",
                        "-o", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "converged: every error within 1% (and from iteration" in r.stdout
    summary = json.loads((tmp_path / "result.json").read_text())
    assert summary["converged"] and summary["settings"]["quick"]
    for key, err in summary["errors"].items():
        assert err <= 0.01, key
    with open(tmp_path / "history.csv", newline="") as f:
        loss = [float(row["loss"]) for row in csv.DictReader(f)]
    assert len(loss) == fit.QUICK["iterations"] and loss[0] == summary["loss_first"]
    assert np.mean(loss[-5:]) * LOSS_FACTOR <= loss[0]
    for name in ("fit_loss.png", "fit_reference.png", "fit_before.png", "fit_after.png"):
        assert read_png(tmp_path / name).size > 0, name


@pytest.mark.parametrize("argv, word", [
    (["--iterations", "-3"], "--iterations"),
    (["--iterations", "ten"], "--iterations"),
    (["--spp", "0"], "--spp"),
    (["--lr", "2"], "--lr"),
    (["--offset", "-0.2"], "--offset"),
])
def test_command_line_refuses_bad_values(argv, word, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["fit", *argv])
    assert e.value.code == 2
    assert word in capsys.readouterr().err


def test_command_line_refuses_variant_without_ad():
    with pytest.raises(SystemExit, match="scalar_rgb has no automatic differentiation"):
        cli.main(["fit", "--variant", "scalar_rgb"])


def test_function_refuses_bad_values(variant_llvm):
    with pytest.raises(ValueError, match="iterations must be a whole number >= 1"):
        fit.fit(iterations=-1)
    with pytest.raises(ValueError, match="res"):
        fit.fit(res=4)
    with pytest.raises(ValueError, match="offset"):
        fit.fit(offset=0.7)
    with pytest.raises(ValueError, match="sppc and sppp are both 0"):
        fit.fit(sppc=0, sppp=0)
    with pytest.raises(ValueError, match="unknown setting.*iteration"):
        fit.fit(iteration=10)
