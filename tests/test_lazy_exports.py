"""Packages whose names load on first use: the same objects as their modules', and `vslam run`'s imports without
the solvers' and the evaluator's scipy modules."""

import subprocess
import sys

import pytest

import vslam.backend
import vslam.evaluation
import vslam.filter


@pytest.mark.parametrize("package", [vslam.backend, vslam.evaluation, vslam.filter])
def test_every_public_name_is_its_modules_object(package):
    for name in package.__all__:
        value = getattr(package, name)
        module = sys.modules[value.__module__] if hasattr(value, "__module__") else None
        assert module is not None and getattr(module, name) is value, name
    assert set(package.__all__) <= set(dir(package))


def test_unknown_name_raises_attribute_error():
    with pytest.raises(AttributeError, match="no_such_name"):
        vslam.backend.no_such_name  # noqa: B018


def test_star_import_gives_all_names():
    ns: dict = {}
    exec("from vslam.backend import *", ns)
    assert set(vslam.backend.__all__) <= set(ns)


def test_run_imports_leave_out_the_solvers_and_the_evaluators_scipy():
    # What `vslam run` imports before its first frame. scipy.linalg itself comes with numba (its BLAS check).
    code = ("import sys, vslam.cli.run, vslam.pipeline, vslam.cli; "
            "print(' '.join(m for m in ('scipy.sparse', 'scipy.spatial', 'scipy.stats', 'open3d', 'matplotlib') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""
