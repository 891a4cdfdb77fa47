"""Loads the native module ``d3d._d3d`` into a process that holds one libtorch and one libmujoco.

The extension links libtorch (from the ``torch`` wheel) and libmujoco 3.17.0 (from the ``mujoco``
wheel) by their sonames and carries neither: importing torch first, and loading the mujoco
wheel's library before the extension, makes the dynamic loader reuse those copies, so a script
that uses torch and d3d together has exactly one libtorch. The model XMLs are the installed
gymnasium's and gymnasium-robotics' own (``$D3D_ASSETS`` overrides them), and the shipped
policies are the package's (``$D3D_POLICIES`` overrides them).
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
from pathlib import Path

import torch

TORCH_SERIES = "2.13."
MUJOCO_LIB = "libmujoco.so.3.17.0"

if not torch.__version__.startswith(TORCH_SERIES):
    raise ImportError(
        f"d3d is built against libtorch {TORCH_SERIES}x and this Python has torch "
        f"{torch.__version__}: pip install 'torch=={TORCH_SERIES}*'"
    )


def _package_dir(name: str) -> Path | None:
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        return None
    return Path(spec.origin).parent


_mujoco = _package_dir("mujoco")
if _mujoco is None or not (_mujoco / MUJOCO_LIB).is_file():
    raise ImportError(
        f"d3d needs the mujoco wheel's {MUJOCO_LIB}: pip install mujoco==3.17.0"
    )
ctypes.CDLL(str(_mujoco / MUJOCO_LIB), mode=ctypes.RTLD_GLOBAL)

from . import _d3d  # noqa: E402  (after torch and libmujoco, on purpose)

ASSET_FOLDERS = {
    "gymnasium": ("gymnasium", "envs/mujoco/assets"),
    "gymnasium_robotics": ("gymnasium_robotics", "envs/assets"),
}


def _set_asset_roots() -> None:
    if os.environ.get("D3D_ASSETS"):
        return
    for prefix, (package, sub) in ASSET_FOLDERS.items():
        root = _package_dir(package)
        if root is not None and (root / sub).is_dir():
            _d3d.set_asset_root(prefix, str(root / sub))


def _find_policies() -> Path | None:
    here = Path(__file__).resolve().parent
    if (here / "policies").is_dir():
        return here / "policies"
    # a source checkout: the repository's policies/ folder
    for up in here.parents:
        if (up / "policies" / "Hopper-v4").is_dir():
            return up / "policies"
    return None


def has_robotics_assets() -> bool:
    """Whether the Adroit tasks' models can be found."""
    if os.environ.get("D3D_ASSETS"):
        return True
    root = _package_dir("gymnasium_robotics")
    return root is not None and (root / ASSET_FOLDERS["gymnasium_robotics"][1]).is_dir()


_set_asset_roots()
if not os.environ.get("D3D_POLICIES"):
    _policies = _find_policies()
    if _policies is not None:
        os.environ["D3D_POLICIES"] = str(_policies)
