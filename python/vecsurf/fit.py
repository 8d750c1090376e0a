"""`python -m vecsurf fit`: inverse rendering of a torus, a worked example.

Reference images of a vector torus are rendered at the true parameters; the
same scene, started 20% off, is fitted back to them with Mitsuba's
`direct_projective` integrator (the gradient of the image, visibility at the
torus's outline included) and Adam on the mean squared image difference. The
unknowns are the torus's constants R and r and a translation (its `to_world`).

One perspective view cannot tell a torus from one s times as large and s times
as far from the camera: with a directional light and a constant background the
two images are the same. So the scene has two cameras about 90 degrees apart,
and the loss is the sum of both images'.

What "20% off" and "within 1%" mean here:

- R and r: the relative error |x - x*| / x*; the start is R = 1.2 R*, r = 0.8 r*;
- the translation t: it has no natural zero, so its error is measured against
  the torus's size, |t - t*| / R*; the start is t* + 0.2 R* (1, 1, -1) / sqrt(3).

Writes to the output folder: reference.exr (the target, both views side by
side), history.csv (every iteration), result.json (the end), and to the
images folder fit_loss.png
(loss and errors against iteration), fit_reference.png, fit_before.png (the
start) and fit_after.png (the end).
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vecsurf.truth import TORUS

#: The true parameters: the README's torus, moved off the origin.
TRUTH = dict(R=1.0, r=0.35, translation=(0.15, -0.1, 0.05))
#: Direction of the start's translation error (unit).
OFFSET_DIRECTION = np.array([1.0, 1.0, -1.0]) / math.sqrt(3.0)
#: The torus's fixed turn (degrees about x), so that neither camera sees it along an axis.
TILT = 20.0
#: Camera positions, both aimed at the origin, about 90 degrees apart.
CAMERAS = ((3.2, -3.4, 2.2), (-3.6, -2.4, 1.0))
#: Ranges the parameters are clamped to after each step.
R_RANGE = (0.5, 2.0)
r_FRACTION = (0.05, 0.9)  # of R: the torus stays a ring torus
T_RANGE = (-1.0, 1.0)     # each component of the translation

#: A full run (70 s on 2 cores) and the quick one the tests run (15 s).
#: spp: primal samples per pixel of each iteration's images; sppc, sppp: the
#: gradient's, interior and primary silhouette; ref_spp: the reference's.
FULL = dict(iterations=100, res=64, spp=32, sppc=8, sppp=1, ref_spp=512, lr=0.02)
QUICK = dict(iterations=50, res=32, spp=32, sppc=8, sppp=1, ref_spp=256, lr=0.02)
#: Adam's first-moment weight: below the default 0.9, which overshoots here
#: (the scale and the distance to the cameras trade off in a long valley).
BETA_1 = 0.8
#: Every final relative error must be at most this.
TOLERANCE = 0.01
#: Seed of the reference, before and after renders (the iterations use others).
IMAGE_SEED = 1 << 20
PARAMETERS = ("R", "r", "translation")


@dataclass
class FitResult:
    """What one run measured: values at the start and end, the history of
    every iteration (values, errors, loss, learning rate, times) and the images
    (one (H, W, 3) array per camera)."""
    truth: dict
    start: dict
    final: dict
    errors: dict  # final relative errors (see the module's documentation)
    history: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    noise_floor: float = 0.0  # the loss at the true values: the primal renders' noise
    reference: list = field(default_factory=list)
    before: list = field(default_factory=list)
    after: list = field(default_factory=list)
    elapsed: float = 0.0

    @property
    def converged(self) -> bool:
        return all(e <= TOLERANCE for e in self.errors.values())

    def settled(self) -> int | None:
        """The first iteration from which every error stays within 1% (None: never)."""
        h = self.history
        worst = np.max([h["err_" + p] for p in PARAMETERS], axis=0)
        above = np.flatnonzero(worst > TOLERANCE)
        if len(above) == 0:
            return 0
        return int(above[-1]) + 1 if above[-1] + 1 < len(worst) else None

    def timing(self) -> dict:
        """Median seconds per iteration (both cameras): all of it, the primal
        renders, the gradient (render_backward) and the ratio of the two. The
        first iteration, which may compile kernels, is left out."""
        h = self.history
        skip = 1 if len(h["time"]) > 1 else 0
        med = {k: float(np.median(h[k][skip:])) for k in ("time", "time_primal", "time_gradient")}
        med["gradient_over_primal"] = med["time_gradient"] / med["time_primal"]
        return med

    def summary(self) -> str:
        def fmt(v):
            return f"{v:.5f}" if np.ndim(v) == 0 else "(" + ", ".join(f"{x:.4f}" for x in v) + ")"

        lines = [f"{'':12s}{'truth':>26s}{'start':>26s}{'final':>26s}{'error':>10s}"]
        for key in PARAMETERS:
            lines.append(f"{key:12s}{fmt(self.truth[key]):>26s}{fmt(self.start[key]):>26s}"
                         f"{fmt(self.final[key]):>26s}{100 * self.errors[key]:9.3f}%")
        loss = self.history["loss"]
        t = self.timing()
        settled = self.settled()
        since = f" (and from iteration {settled} on)" if settled is not None else ""
        s = self.settings
        lines += [
            f"loss {loss[0]:.3e} -> {loss[-1]:.3e} ({loss[0] / loss[-1]:.0f}x lower; at the "
            f"true values {self.noise_floor:.3e}) in {len(loss)} iterations, {self.elapsed:.1f} s",
            f"per iteration {t['time']:.3f} s: primal {t['time_primal']:.3f} s ({s['spp']} spp), "
            f"gradient {t['time_gradient']:.3f} s (sppc {s['sppc']}, sppp {s['sppp']}) = "
            f"{t['gradient_over_primal']:.1f}x the primal; {len(CAMERAS)} cameras, "
            f"{s['res']}x{s['res']} each",
            "converged: every error within 1%" + since if self.converged
            else "NOT converged: an error is above 1%"]
        return "\n".join(lines)


def start_values(offset: float = 0.2, truth: dict = TRUTH) -> dict:
    """The initial guess: every parameter `offset` off (see the module's documentation)."""
    t = np.asarray(truth["translation"], float) + offset * truth["R"] * OFFSET_DIRECTION
    return dict(R=truth["R"] * (1 + offset), r=truth["r"] * (1 - offset), translation=t)


def errors(values: dict, truth: dict = TRUTH) -> dict:
    """Relative errors: R and r against themselves, the translation against R*."""
    dt = np.asarray(values["translation"], float) - np.asarray(truth["translation"], float)
    return dict(R=abs(values["R"] - truth["R"]) / truth["R"],
                r=abs(values["r"] - truth["r"]) / truth["r"],
                translation=float(np.linalg.norm(dt)) / truth["R"])


def learning_rate(lr: float, it: int, iterations: int) -> float:
    """lr for the first half of the run, then down exponentially to lr / 20 at
    the end: the first half travels, the second averages the noise out."""
    half = iterations // 2
    if it < half:
        return lr
    return lr * (1 / 20) ** ((it - half) / max(iterations - 1 - half, 1))


def scene_dict(res: int, spp: int, sppc: int, sppp: int) -> dict:
    """The torus (id `torus`) under a sun and a constant sky, seen by two cameras."""
    import mitsuba as mi

    def camera(origin):
        return {"type": "perspective", "fov": 40,
                "to_world": mi.ScalarTransform4f().look_at(origin, [0, 0, 0], [0, 0, 1]),
                "sampler": {"type": "independent", "sample_count": spp},
                # sample_border: the projective integrator's advice for moving shapes
                "film": {"type": "hdrfilm", "width": res, "height": res,
                         "rfilter": {"type": "box"}, "pixel_format": "rgb",
                         "sample_border": True}}

    return {
        "type": "scene",
        # sppi = 0: the visibility seen indirectly (the torus shadowing itself)
        # is left out of the gradient. That only weakens it: at the true values
        # the expected gradient is zero whatever the estimator
        "integrator": {"type": "direct_projective", "sppc": sppc, "sppp": sppp, "sppi": 0},
        **{f"camera{k}": camera(o) for k, o in enumerate(CAMERAS)},
        "sun": {"type": "directional", "direction": [-1.0, 0.6, -1.5], "irradiance": 2.5},
        "sky": {"type": "constant", "radiance": 0.4},
        "torus": dict(TORUS, bsdf={"type": "diffuse",
                                   "reflectance": {"type": "rgb", "value": [0.75, 0.45, 0.2]}}),
    }


def to_world(translation):
    """The torus's placement: its fixed tilt, then the translation being fitted."""
    import mitsuba as mi

    return mi.Transform4f().translate(translation) @ mi.Transform4f().rotate([1, 0, 0], TILT)


def _set(params, R, r, translation) -> None:
    params["torus.R"] = R
    params["torus.r"] = r
    params["torus.to_world"] = to_world(translation)
    params.update()  # new values rebuild the torus's tree


def _render_views(scene, params, spp: int, seed: int) -> list:
    """One image per camera; spp = 0 takes the scene's (and the integrator's
    sppc, sppp for the gradient)."""
    import mitsuba as mi

    return [mi.render(scene, params, sensor=k, seed=seed + k, spp=spp)
            for k in range(len(scene.sensors()))]


def _check(name: str, value, low, high=math.inf, integer=False) -> None:
    ok = (isinstance(value, (int, np.integer)) if integer
          else isinstance(value, (int, float, np.floating)))
    if isinstance(value, bool) or not ok or not (low <= value < high):
        kind = "a whole number" if integer else "a number"
        bound = f">= {low:g}" if high == math.inf else f"in [{low:g}, {high:g})"
        raise ValueError(f"fit: {name} must be {kind} {bound}, got {value!r}")


def settings(quick: bool = False, **given) -> dict:
    """The run's settings: FULL (or QUICK) with the values given (not None),
    checked."""
    cfg = dict(QUICK if quick else FULL)
    unknown = set(given) - set(cfg)
    if unknown:
        raise ValueError(f"fit: unknown setting(s) {', '.join(sorted(unknown))}; "
                         f"known: {', '.join(cfg)}")
    cfg.update({k: v for k, v in given.items() if v is not None})
    _check("iterations", cfg["iterations"], 1, integer=True)
    _check("res", cfg["res"], 8, integer=True)
    for key in ("spp", "ref_spp"):
        _check(key, cfg[key], 1, integer=True)
    for key in ("sppc", "sppp"):
        _check(key, cfg[key], 0, integer=True)
    if cfg["sppc"] + cfg["sppp"] == 0:
        raise ValueError("fit: sppc and sppp are both 0: there would be no gradient")
    _check("lr", cfg["lr"], 1e-6, 1.0)
    return cfg


def fit(quick: bool = False, offset: float = 0.2, seed: int = 0, progress: bool = True,
        **given) -> FitResult:
    """Fit R, r and the translation of the torus to its reference images.

    Settings (iterations, res, spp, sppc, sppp, ref_spp, lr) left out or None
    take the full run's values (FULL) or, with `quick`, the quick run's (QUICK).
    lr is Adam's learning rate for R and the translation (r's is r*/R* of it:
    steps in proportion to each parameter's size), held for the first half of
    the run and then lowered to lr / 20. `offset` is how far off the start is
    (0.2: 20%), `seed` varies the iterations' samples.
    """
    import drjit as dr
    import mitsuba as mi
    from tqdm import tqdm

    import vecsurf

    if "_ad_" not in mi.variant():
        raise RuntimeError(f"fit: variant '{mi.variant()}' has no automatic differentiation; "
                           "set an *_ad_* variant (e.g. llvm_ad_rgb) first")
    cfg = settings(quick, **given)
    _check("offset", offset, 0.0, 0.5)
    _check("seed", seed, 0, 1 << 15, integer=True)

    t0 = time.perf_counter()
    scene = vecsurf.load_dict(scene_dict(cfg["res"], cfg["spp"], cfg["sppc"], cfg["sppp"]))
    params = mi.traverse(scene)
    truth = dict(TRUTH, translation=np.array(TRUTH["translation"], float))
    start = start_values(offset)

    _set(params, truth["R"], truth["r"], mi.Vector3f(truth["translation"]))
    reference = _render_views(scene, None, cfg["ref_spp"], IMAGE_SEED)
    dr.eval(reference)
    # The loss a perfect fit would have: the iterations' images are this noisy
    floor = [sum(dr.mean(dr.square(img - ref), axis=None).array[0]
                 for img, ref in zip(_render_views(scene, None, 0, IMAGE_SEED + 2 * k + 2),
                                     reference))
             for k in range(4)]
    _set(params, start["R"], start["r"], mi.Vector3f(start["translation"]))
    before = [np.array(v) for v in _render_views(scene, None, cfg["ref_spp"], IMAGE_SEED)]

    opt = mi.ad.Adam(lr=cfg["lr"], beta_1=BETA_1)
    opt["torus.R"] = mi.Float(start["R"])
    opt["torus.r"] = mi.Float(start["r"])
    opt["translation"] = mi.Vector3f(start["translation"])

    def clamp_and_apply():
        opt["torus.R"] = dr.clip(opt["torus.R"], *R_RANGE)
        opt["torus.r"] = dr.clip(opt["torus.r"], r_FRACTION[0] * opt["torus.R"],
                                 r_FRACTION[1] * opt["torus.R"])
        opt["translation"] = dr.clip(opt["translation"], *T_RANGE)
        _set(params, opt["torus.R"], opt["torus.r"], opt["translation"])

    def values():
        return dict(R=float(opt["torus.R"][0]), r=float(opt["torus.r"][0]),
                    translation=np.array(opt["translation"], float).ravel())

    n = cfg["iterations"]
    history = {k: [] for k in ("loss", "lr", *PARAMETERS, *(f"err_{p}" for p in PARAMETERS),
                               "time_primal", "time_gradient", "time")}
    clamp_and_apply()
    with tqdm(total=n, desc="vecsurf fit", unit="it", disable=not progress) as bar:
        for it in range(n):
            lr = learning_rate(cfg["lr"], it, n)
            opt.set_learning_rate({"torus.R": lr, "translation": lr,
                                   "torus.r": lr * truth["r"] / truth["R"]})
            v = values()
            tic = time.perf_counter()
            images = _render_views(scene, params, 0, (seed << 16) + 2 * it)
            dr.eval(images)
            dr.sync_thread()
            tac = time.perf_counter()
            # One loss over both cameras, one backward pass: a second pass would
            # find the edges from the translation to to_world already cleared
            loss = sum(dr.mean(dr.square(img - ref), axis=None)
                       for img, ref in zip(images, reference))
            dr.backward(loss)
            dr.eval(dr.grad(opt["torus.R"]), dr.grad(opt["torus.r"]), dr.grad(opt["translation"]))
            dr.sync_thread()
            toc = time.perf_counter()
            opt.step()
            clamp_and_apply()

            e = errors(v, truth)
            for key in PARAMETERS:
                history[key].append(v[key])
                history["err_" + key].append(e[key])
            history["loss"].append(float(loss.array[0]))
            history["lr"].append(lr)
            history["time_primal"].append(tac - tic)
            history["time_gradient"].append(toc - tac)
            history["time"].append(time.perf_counter() - tic)
            bar.set_postfix(loss=f"{history['loss'][-1]:.2e}", R=f"{v['R']:.4f}",
                            r=f"{v['r']:.4f}")
            bar.update()

    final = values()
    after = [np.array(v) for v in _render_views(scene, None, cfg["ref_spp"], IMAGE_SEED)]
    return FitResult(truth=truth, start=start, final=final, errors=errors(final, truth),
                     history=history, settings=dict(cfg, offset=offset, quick=quick, seed=seed),
                     noise_floor=float(np.mean(floor)),
                     reference=[np.array(v) for v in reference], before=before, after=after,
                     elapsed=time.perf_counter() - t0)


# ---------------------------------------------------------------------------
#  Output
# ---------------------------------------------------------------------------

def side_by_side(views: list) -> np.ndarray:
    """The cameras' images in one row."""
    return np.ascontiguousarray(np.concatenate(views, axis=1), dtype=np.float32)


def write_history(result: FitResult, path: Path) -> None:
    h = result.history
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "loss", "lr", "R", "r", "tx", "ty", "tz", "err_R", "err_r",
                    "err_translation", "time_primal", "time_gradient", "time"])
        for i in range(len(h["loss"])):
            w.writerow([i, h["loss"][i], h["lr"][i], h["R"][i], h["r"][i], *h["translation"][i],
                        h["err_R"][i], h["err_r"][i], h["err_translation"][i],
                        h["time_primal"][i], h["time_gradient"][i], h["time"][i]])


def plot(result: FitResult, path: Path) -> None:
    """Loss, and each parameter's relative error, against iteration."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result.history
    it = np.arange(len(h["loss"]))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    ax1.semilogy(it, h["loss"], label="loss (both cameras)")
    ax1.axhline(result.noise_floor, color="gray", ls=":", label="loss at the true values")
    ax1.set_ylabel("mean squared image difference")
    ax1.set_title("loss")
    labels = {"R": "R: |R - R*| / R*", "r": "r: |r - r*| / r*",
              "translation": "translation: |t - t*| / R*"}
    for key in PARAMETERS:
        ax2.semilogy(it, h["err_" + key], label=labels[key])
    ax2.axhline(TOLERANCE, color="k", ls="--", lw=1, label="1%")
    ax2.set_ylabel("relative error")
    ax2.set_title("parameters")
    for ax in (ax1, ax2):
        ax.set_xlabel("iteration")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    s = result.settings
    fig.suptitle(f"fitting a torus: Adam, direct_projective, {len(CAMERAS)} cameras "
                 f"{s['res']}x{s['res']}, {s['spp']} spp (gradient: sppc {s['sppc']}, "
                 f"sppp {s['sppp']})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_json(result: FitResult, path: Path) -> None:
    """The run's settings, values, errors, loss and times (not the images)."""
    from vecsurf import bench

    def plain(d):
        return {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v)
                for k, v in d.items()}

    out = dict(truth=plain(result.truth), start=plain(result.start), final=plain(result.final),
               errors=result.errors, converged=result.converged, tolerance=TOLERANCE,
               loss_first=result.history["loss"][0], loss_last=result.history["loss"][-1],
               noise_floor=result.noise_floor, iterations=len(result.history["loss"]),
               settled=result.settled(),
               settings=result.settings, timing=result.timing(), elapsed=result.elapsed,
               machine=bench.machine())
    path.write_text(json.dumps(out, indent=2) + "\n")


def write_outputs(result: FitResult, output, images=None) -> dict:
    """reference.exr, history.csv and result.json into `output`; fit_loss.png
    and the reference, before and after PNGs into `images` (default: `output`)."""
    import mitsuba as mi

    output = Path(output)
    images = Path(images) if images is not None else output
    output.mkdir(parents=True, exist_ok=True)
    images.mkdir(parents=True, exist_ok=True)
    paths = dict(exr=output / "reference.exr", history=output / "history.csv",
                 json=output / "result.json", plot=images / "fit_loss.png")
    mi.Bitmap(side_by_side(result.reference)).write(str(paths["exr"]))
    for key in ("reference", "before", "after"):
        paths[key] = images / f"fit_{key}.png"
        bmp = mi.Bitmap(side_by_side(getattr(result, key)))
        bmp.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8,
                    srgb_gamma=True).write(str(paths[key]))
    write_history(result, paths["history"])
    write_json(result, paths["json"])
    plot(result, paths["plot"])
    return paths


def run(args) -> int:
    """The command line's `fit`: run, print, write; 1 if it did not converge."""
    try:
        result = fit(quick=args.quick, offset=args.offset, seed=args.seed,
                     progress=not args.no_progress, iterations=args.iterations, res=args.res,
                     spp=args.spp, sppc=args.sppc, sppp=args.sppp, ref_spp=args.ref_spp,
                     lr=args.lr)
    except ValueError as e:  # settings the parser could not check alone
        print(f"vecsurf {e}", file=sys.stderr)
        return 2
    paths = write_outputs(result, args.output, args.images)
    print(result.summary())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0 if result.converged else 1
