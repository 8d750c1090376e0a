"""A fuzz of the surface language: random expressions and ranges, each loaded as
a vectorsurface in a worker process (a crash ends the worker, not the run).

Every load must finish within LOAD_LIMIT seconds, either with a tree or with
a refusal that names the plugin and the cause. `python -m vecsurf fuzz
--count 10000` runs the issue's whole fuzz; the tests run a few hundred.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np

LOAD_LIMIT = 10.0

_UNARY = ["sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh", "exp", "log",
          "sqrt", "abs"]
_BINARY = ["atan2", "pow", "min", "max"]


def random_expression(rng: np.random.Generator, depth: int = 0) -> str:
    """An expression of the surface language, up to four levels deep."""
    r = rng.random()
    if depth >= 4 or r < 0.25:
        leaf = rng.random()
        if leaf < 0.35:
            return "u"
        if leaf < 0.7:
            return "v"
        if leaf < 0.8:
            return str(rng.choice(["pi", "e", "k"]))
        return repr(round(float(rng.normal(0, 3)), int(rng.integers(0, 4))))
    if r < 0.55:
        op = str(rng.choice(["+", "-", "*", "/", "^"]))
        a, b = random_expression(rng, depth + 1), random_expression(rng, depth + 1)
        if op == "^" and rng.random() < 0.7:
            b = str(int(rng.integers(-3, 6)))
        return f"({a} {op} {b})"
    if r < 0.85:
        return f"{rng.choice(_UNARY)}({random_expression(rng, depth + 1)})"
    if r < 0.95:
        return f"{rng.choice(_BINARY)}({random_expression(rng, depth + 1)}, {random_expression(rng, depth + 1)})"
    return f"-{random_expression(rng, depth + 1)}"


def random_shape(rng: np.random.Generator, gamma: float | None = None) -> dict:
    """x, y, z random expressions with random (sometimes empty or reversed) ranges."""
    shape = {c: random_expression(rng) for c in "xyz"}
    for p in "uv":
        lo = float(rng.uniform(-4, 4))
        width = float(10 ** rng.uniform(-4, 1.2))
        if rng.random() < 0.02:
            width = -width  # a reversed range: must be refused by name
        shape[f"{p}_min"], shape[f"{p}_max"] = lo, lo + width
    shape["k"] = round(float(rng.uniform(0.1, 3)), 3)
    if gamma is not None:
        shape["gamma"] = gamma
    return shape


_WORKER = r"""
import json, sys, time
import mitsuba as mi
import vecsurf
mi.set_variant("scalar_rgb")
for line in sys.stdin:
    shape = json.loads(line)
    t0 = time.perf_counter()
    try:
        s = mi.load_dict(dict(shape, type="vectorsurface"))
        status, msg = "loaded", ""
        formula = [l.strip() for l in str(s).splitlines() if l.strip().startswith("formula =")][0]
    except Exception as e:
        status, msg, formula = "refused", str(e), ""
    print(json.dumps({"status": status, "seconds": time.perf_counter() - t0, "message": msg,
                      "formula": formula}), flush=True)
"""


def run_fuzz(count: int, seed: int = 0, gamma: float | None = None, batch: int = 500):
    """Load `count` random shapes in worker processes; returns (results, problems)
    where a problem is a crash, a hang, a slow load or a refusal without a cause."""
    rng = np.random.default_rng(seed)
    shapes = [random_shape(rng, gamma) for _ in range(count)]
    results, problems = [], []
    for b in range(0, count, batch):
        part = shapes[b:b + batch]
        todo = "\n".join(json.dumps(s) for s in part) + "\n"
        t0 = time.perf_counter()
        try:
            r = subprocess.run([sys.executable, "-c", _WORKER], input=todo, capture_output=True,
                               text=True, timeout=LOAD_LIMIT * len(part) + 60)
        except subprocess.TimeoutExpired:
            problems.append(("hang", part[0], f"batch from {b} still running after "
                             f"{time.perf_counter() - t0:.0f} s"))
            continue
        # (a line may begin with the colour reset of a warning printed before it)
        lines = [json.loads(x[x.index("{"):]) for x in r.stdout.splitlines()
                 if x.rstrip().endswith("}") and "{" in x]
        if r.returncode != 0 or len(lines) != len(part):
            bad = part[len(lines)] if len(lines) < len(part) else part[-1]
            problems.append(("crash", bad, r.stderr[-2000:]))
        for shape, res in zip(part, lines):
            results.append(res)
            if res["seconds"] > LOAD_LIMIT:
                problems.append(("slow", shape, f"{res['seconds']:.1f} s"))
            if res["status"] == "refused" and not _names_cause(res["message"]):
                problems.append(("unclear", shape, res["message"]))
            # Every formula that loads runs as native code (compiled_formula.h checks
            # it against the interpreter: random expressions over every function)
            if res["status"] == "loaded" and "compiled" not in res.get("formula", ""):
                problems.append(("interpreted", shape, res["formula"]))
    return results, problems


def _names_cause(message: str) -> bool:
    """A refusal names the plugin and says what is wrong (a parameter, the
    surface's values, or its sampling)."""
    return "vectorsurface" in message and any(k in message for k in (
        "parameter", "not finite", "must be", "degenerate", "max_samples", "does not depend",
        "operations", "constant", "no area"))


def run(args) -> int:
    t0 = time.perf_counter()
    results, problems = run_fuzz(args.count, args.seed, args.gamma)
    loaded = sum(r["status"] == "loaded" for r in results)
    slowest = max((r["seconds"] for r in results), default=0.0)
    print(f"{len(results)} of {args.count} loads reported: {loaded} loaded, "
          f"{len(results) - loaded} refused with a cause; slowest load {slowest:.2f} s; "
          f"{time.perf_counter() - t0:.0f} s in all")
    for kind, shape, what in problems[:20]:
        print(f"  {kind}: {what.strip()[:300]}\n    {shape}")
    print(f"{len(problems)} problems")
    return 0 if not problems else 1
