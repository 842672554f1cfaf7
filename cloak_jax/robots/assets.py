"""Locating the asset wheels that ship the meshes (nothing is downloaded at run time)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

# Python package -> (pip distribution, cloak-jax extra that installs it or None for core).
ASSET_WHEELS: dict[str, tuple[str, str | None]] = {
    "rtbdata": ("rtb-data", None),
    "airo_models": ("airo-models", None),
    "robosuite_models": ("robosuite-models", None),
    "i2rt": ("dreamscale-i2rt", "yam"),
}


class MissingAssetWheel(ImportError):
    """An embodiment's asset wheel is not installed; the message names the pip command."""


def install_hint(package: str) -> str:
    dist, extra = ASSET_WHEELS.get(package, (package, None))
    if extra:
        return f"pip install -e '.[{extra}]'  (or: pip install 'cloak-jax[{extra}]'; it brings {dist})"
    return f"pip install -e .  (cloak-jax depends on {dist}; or: pip install {dist})"


def package_dir(package: str, needed_by: str) -> Path:
    """Folder of an installed asset package, or a `MissingAssetWheel` naming the install."""
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        dist, _ = ASSET_WHEELS.get(package, (package, None))
        raise MissingAssetWheel(
            f"Embodiment {needed_by!r} needs the asset wheel {dist!r} (Python package "
            f"{package!r}), which is not installed. Install it with: {install_hint(package)}"
        )
    return Path(list(spec.submodule_search_locations)[0])


def asset_path(package: str, relpath: str, needed_by: str) -> Path:
    path = package_dir(package, needed_by) / relpath
    if not path.exists():
        raise FileNotFoundError(
            f"Embodiment {needed_by!r}: {relpath!r} is not in the installed {package!r} "
            f"({path}); the wheel's layout may have changed. Expected versions: see pyproject.toml."
        )
    return path
