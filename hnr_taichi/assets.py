"""Where the shipped assets are: one locator, one environment variable.

The ``assets/`` folder (furniture catalog, synthetic CLIP, HNR and policy checkpoints, episodes,
instruction templates, house meshes, ...) is found, first match wins:

1. ``$HNR_TAICHI_ASSETS`` (:data:`ASSETS_ENV`) when set and non-empty; the old name
   ``$HNR_ASSETS`` is still read, with a DeprecationWarning;
2. the ``assets/`` folder of the source checkout the package runs from (an editable install or
   ``PYTHONPATH=<checkout>``);
3. the installed copy: a wheel ships ``assets/`` as the data package ``hnr_taichi_assets``
   (pyproject.toml maps it with ``package-dir``).

When none exists the checkout's path is returned anyway, so that a missing asset is reported
under the path it was expected at.

Example::

    from hnr_taichi.assets import assets_dir
    templates = assets_dir() / "instruction_templates.json"
"""

from __future__ import annotations

import importlib.util
import os
import warnings
from pathlib import Path

__all__ = ["ASSETS_ENV", "ASSETS_PACKAGE", "DEFAULT_HNR_FILE", "assets_dir", "recorded_asset"]

ASSETS_ENV = "HNR_TAICHI_ASSETS"  # environment variable naming the assets folder
ASSETS_PACKAGE = "hnr_taichi_assets"  # the assets folder's name as installed package data
# the default HNR checkpoint (hnr-eval, hnr-bench decision, navigation), inside assets_dir()
DEFAULT_HNR_FILE = "hnr/hnr_small_v4.pt"
_DEPRECATED_ENV = "HNR_ASSETS"
_CHECKOUT = Path(__file__).resolve().parents[1]  # the folder above the hnr_taichi package


def assets_dir() -> Path:
    """The project's ``assets/`` folder (see the module docstring for the order of the places
    it is looked for)."""
    env = os.environ.get(ASSETS_ENV)
    if env:
        return Path(env)
    old = os.environ.get(_DEPRECATED_ENV)
    if old:
        warnings.warn(
            f"${_DEPRECATED_ENV} is deprecated, set ${ASSETS_ENV} instead",
            DeprecationWarning,
            stacklevel=2,
        )
        return Path(old)
    checkout = _CHECKOUT / "assets"
    if checkout.is_dir() and (_CHECKOUT / "pyproject.toml").is_file():
        return checkout
    installed = _installed_assets()
    return installed if installed is not None else checkout


def recorded_asset(spec: str | None) -> str | None:
    """A file spec a checkpoint recorded at training time, usable from anywhere: a relative
    ``assets/...`` path that does not exist from the working folder is taken inside
    `assets_dir` (the checkout's or the installed copy) when it is there; every other spec (an
    absolute or existing path, ``synthetic``, an open_clip tag, None) is returned as it is."""
    if spec is None:
        return None
    path = Path(spec)
    if path.is_absolute() or path.exists() or not path.parts or path.parts[0] != "assets":
        return spec
    inside = assets_dir().joinpath(*path.parts[1:])
    return str(inside) if inside.exists() else spec


def _installed_assets() -> Path | None:
    """The folder of the installed ``hnr_taichi_assets`` data package, or None."""
    try:
        spec = importlib.util.find_spec(ASSETS_PACKAGE)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for location in spec.submodule_search_locations:
        if Path(location).is_dir():
            return Path(location)
    return None
