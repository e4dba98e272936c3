"""One name, one thing: no submodule shadows a public function of ``jaxrt`` or ``jaxrt.scenes``.

Importing a submodule binds its name on the parent package; a module that shares its name with
a public function would silently replace that function. Walking (and so importing) every
submodule first, then checking the public names, catches that whatever the import order.
"""

import importlib
import inspect
import os
import pkgutil
from pathlib import Path

import pytest

import jaxrt
import jaxrt.scenes

PUBLIC_FUNCTIONS = {
    jaxrt: (
        "build",
        "intersect",
        "render",
        "prepare_render",
        "heatmap",
        "compare_heatmaps",
        "save_heatmaps",
        "depth_profile",
        "format_depth_profiles",
        "plot_depth_profiles",
        "load",
        "save",
        "read_image",
        "write_image",
        "default_light_intensity",
    ),
    jaxrt.scenes: (
        "balls",
        "tree",
        "ships",
        "default",
        "get",
        "names",
        "paper_resolution",
        "table1",
        "format_table1",
        "sphereflake_spheres",
        "tree_branches",
    ),
}


def _all_submodules():
    names = []
    for info in pkgutil.walk_packages(jaxrt.__path__, prefix="jaxrt."):
        importlib.import_module(info.name)
        names.append(info.name)
    return names


def test_every_submodule_imports_and_no_public_function_is_shadowed():
    names = _all_submodules()
    assert "jaxrt.builders.kd" in names and "jaxrt.renderer.driver" in names
    for package, functions in PUBLIC_FUNCTIONS.items():
        for name in functions:
            obj = getattr(package, name)
            assert inspect.isfunction(obj), f"{package.__name__}.{name} is {obj!r}"
            assert not inspect.ismodule(obj)


def test_no_public_name_is_a_module_after_every_import():
    """Whatever was imported, every name in ``__all__`` is still what it was exported as."""
    _all_submodules()
    for package in (jaxrt, jaxrt.scenes):
        for name in package.__all__:
            obj = getattr(package, name)
            assert name == "scenes" or not inspect.ismodule(obj), f"{package.__name__}.{name}"


def test_no_submodule_name_equals_a_public_name():
    """A public attribute of a package is never also the name of one of its submodules."""
    for package in (jaxrt, jaxrt.scenes):
        subs = {m.name for m in pkgutil.iter_modules(package.__path__)}
        public = set(getattr(package, "__all__", ()))
        assert not (subs & (public - {"scenes"})), subs & public


def test_all_lists_only_existing_names():
    for package in (jaxrt, jaxrt.scenes):
        for name in package.__all__:
            assert hasattr(package, name), f"{package.__name__}.__all__ names missing {name}"


def test_ci_tests_the_installed_package():
    """Under CI (a fresh non-editable install), jaxrt comes from site-packages, not the clone."""
    if not os.environ.get("CI"):
        pytest.skip("CI only: a developer's editable install imports the checkout on purpose")
    repo = Path(__file__).resolve().parents[1]
    assert not Path(jaxrt.__file__).resolve().is_relative_to(repo), jaxrt.__file__
