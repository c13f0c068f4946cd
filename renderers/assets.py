"""Where the project's NAO URDF lives, in a source checkout and in an installed wheel."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

URDF_NAME = "nao_left_arm.urdf"


def urdf_path() -> Path:
    """Path of the NAO URDF. ``PIXELAI_URDF`` overrides it (for experiments with other geometry)."""
    override = os.environ.get("PIXELAI_URDF")
    if override:
        path = Path(override)
    else:
        # Installed wheels carry urdf/ as the data package renderers.urdf (pyproject.toml).
        try:
            path = Path(str(resources.files("renderers.urdf") / URDF_NAME))
        except ModuleNotFoundError:
            path = Path(__file__).resolve().parents[1] / "urdf" / URDF_NAME
        if not path.is_file():
            path = Path(__file__).resolve().parents[1] / "urdf" / URDF_NAME
    if not path.is_file():
        raise FileNotFoundError(
            f"Expected the NAO URDF at {path}; got no file. Regenerate it with "
            "`python urdf/make_nao_urdf.py` or set PIXELAI_URDF."
        )
    return path
