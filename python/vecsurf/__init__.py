"""vecsurf: vector-defined analytic surfaces F = f(u, v) for Mitsuba 3.

Importing the package puts its folder on Mitsuba's file resolver, so that
``<shape type="vectorsurface">`` works in every variant, set before or after
the import::

    import mitsuba as mi
    import vecsurf
    mi.set_variant("llvm_ad_rgb")
    scene = mi.load_file(vecsurf.default_scene())

``vecsurf.load_file`` and ``vecsurf.load_dict`` load a scene like Mitsuba's
functions of the same names, and give every vectorsurface that lacks ``gamma``
or ``min_distance`` the values its scene's sensors call for (see
``vecsurf.accuracy``).
"""

from __future__ import annotations

import os
from pathlib import Path

__version__ = "0.1.0"

#: The folder that holds ``plugins/vectorsurface.so``; Mitsuba's plugin
#: manager looks for ``plugins/<type>.so`` under every resolver path.
PLUGIN_DIR = Path(__file__).resolve().parent

#: Variants of the Mitsuba wheel that can trace a vector surface.
CPU_VARIANTS = (
    "scalar_rgb", "scalar_spectral", "scalar_spectral_polarized",
    "llvm_ad_rgb", "llvm_ad_mono", "llvm_ad_mono_polarized",
    "llvm_ad_spectral", "llvm_ad_spectral_polarized",
)


def plugin_dir() -> str:
    """The folder to pass to ``mitsuba -a`` or ``mi.file_resolver().prepend``."""
    return str(PLUGIN_DIR)


def plugin_path(name: str = "vectorsurface") -> Path:
    return PLUGIN_DIR / "plugins" / f"{name}.so"


def default_scene() -> str:
    """Path of the bundled default scene (a torus on a floor)."""
    return str(PLUGIN_DIR / "scenes" / "torus.xml")


def teapot_path() -> str:
    """Path of Newell's teapot (32 bicubic Bezier patches, BPT layout) in the package."""
    return str(PLUGIN_DIR / "data" / "teapot.bpt")


def register() -> None:
    """Put the plugin folder on Mitsuba's file resolver (idempotent)."""
    import mitsuba as mi

    if not plugin_path().exists():
        raise ImportError(
            f"vecsurf: the compiled plugin {plugin_path()} is missing; "
            "reinstall the package with `pip install .` from the vecsurf checkout")
    fr = mi.file_resolver()
    if not any(os.path.samefile(str(p), plugin_dir()) for p in fr if os.path.isdir(str(p))):
        fr.prepend(plugin_dir())


register()

from .accuracy import load_dict, load_file  # noqa: E402  (needs the plugin folder)

__all__ = ["PLUGIN_DIR", "CPU_VARIANTS", "plugin_dir", "plugin_path", "default_scene",
           "teapot_path", "register", "load_file", "load_dict", "__version__"]
