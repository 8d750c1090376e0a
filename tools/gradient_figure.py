#!/usr/bin/env python3
"""The figure of docs/differentiable.md: a torus, and d(image)/dR by direct_projective
(forward mode) beside central differences of renders, in the scene of
tests/test_image_gradients.py at 96 x 96."""
from pathlib import Path
import numpy as np, drjit as dr, mitsuba as mi
mi.set_variant("llvm_ad_rgb")
import sys; ROOT = Path(__file__).resolve().parent.parent; sys.path.insert(0, str(ROOT / "tests"))
mi.set_log_level(mi.LogLevel.Error)
import test_image_gradients as T
from conftest import TORUS
import matplotlib; matplotlib.use("Agg"); import matplotlib.pyplot as plt
T.SIZE = 96
sc = T.scene_with(TORUS, eye=[0, -3.5, 3.5], up=[0, 0, 1])
T.K = 4
ad = T.gradient_images(sc, T.set_R, spp=128).mean(0)
T.FD_SPP = 2048
fd = T.central_differences(sc, T.set_R).mean(0)
img = np.array(mi.render(sc, spp=64))

m = np.quantile(np.abs(fd), 0.995)
fig, ax = plt.subplots(1, 3, figsize=(9, 3.5))
ax[0].imshow(np.clip(img, 0, 1) ** (1 / 2.2)); ax[0].set_title("the torus (direct_projective)")
ax[1].imshow(ad, cmap="RdBu_r", vmin=-m, vmax=m); ax[1].set_title("d image / dR: AD, 4 x 128 spp")
ax[2].imshow(fd, cmap="RdBu_r", vmin=-m, vmax=m); ax[2].set_title("central differences, h = 0.02")
for a in ax: a.set_axis_off()
plt.tight_layout(pad=1.5); plt.savefig(str(ROOT / "docs" / "images" / "gradient_torus_R.png"), dpi=100)
print("corr", np.corrcoef(ad.ravel(), fd.ravel())[0, 1], "sums", ad.sum(), fd.sum())
