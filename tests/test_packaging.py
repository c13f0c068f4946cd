"""pyproject.toml: every package of the source tree is in the wheel's package list."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_with_an_init_is_listed_in_pyproject():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    dirs = {name: ROOT / Path(*name.split(".")) for name in listed}
    dirs.update({name: ROOT / path for name, path in config.get("package-dir", {}).items()})
    for top in ("pixelai", "renderers"):
        for init in (ROOT / top).rglob("__init__.py"):
            name = ".".join(init.parent.relative_to(ROOT).parts)
            assert name in listed, f"Expected package {name!r} in pyproject's [tool.setuptools] packages; got {sorted(listed)}"
    missing = [name for name, path in dirs.items() if not path.is_dir()]
    assert not missing, f"Expected a folder for every listed package; got none for {missing}"
