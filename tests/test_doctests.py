"""The doctests of every module of the package, one case per module (``doctest.testmod`` with
ELLIPSIS and NORMALIZE_WHITESPACE); a module whose optional dependency (pyigtl, rclpy,
ur_rtde, franky) is missing is skipped, and so is ``sonoservo.__main__`` (importing it runs
the CLI)."""

from __future__ import annotations

import contextlib
import doctest
import importlib
import io
import pkgutil

import pytest

import sonoservo

#: top-level names of the optional dependencies (ur_rtde installs rtde_control/rtde_receive)
OPTIONAL = {"pyigtl", "rclpy", "geometry_msgs", "ur_rtde", "rtde_control", "rtde_receive", "franky"}
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def _modules() -> list[str]:
    names = [sonoservo.__name__]
    for info in pkgutil.walk_packages(sonoservo.__path__, sonoservo.__name__ + ".", onerror=lambda name: None):
        if info.name.rsplit(".", 1)[-1] != "__main__":
            names.append(info.name)
    return sorted(names)


def _import(name: str):
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        missing = (getattr(exc, "name", None) or "").split(".")[0]
        if missing in OPTIONAL:
            pytest.skip(f"{name} needs the optional {missing}")
        raise


@pytest.mark.parametrize("name", _modules())
def test_module_doctests(name):
    mod = _import(name)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):   # doctest reports failures on stdout
        res = doctest.testmod(mod, optionflags=FLAGS, verbose=False)
    assert res.failed == 0, f"{res.failed} of {res.attempted} doctest examples of {name} failed:\n{out.getvalue()}"
