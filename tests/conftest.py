"""Shared fixtures: the folder of test meshes, and the device the tests run on.

Tests about the Stanford models themselves (their triangle counts, the shipped descriptions that
name them) carry the ``stanford_data`` marker, and so does every test that asks for the
``data_dir`` fixture. Where the data folder (``$HBAO_WARP_DATA``, else ``shared/data`` beside the
checkout) lacks ``stanford/`` or ``scenes/`` they are not collected, and the summary says how many
and what to set; where it has both, every test runs. Tests of the code's behaviour use procedural
meshes (``builtin_scene("knot")`` and the other built-ins), so they run on any clone.
"""

import pytest

from hbao_warp.config import DATA_ENV
from hbao_warp.config import data_dir as _data_dir

MARKER = "stanford_data"
_LEFT_OUT = pytest.StashKey[tuple]()


def _has_data(path) -> bool:
    return (path / "stanford").is_dir() and (path / "scenes").is_dir()


def _needs_data(item) -> bool:
    return item.get_closest_marker(MARKER) is not None or "data_dir" in getattr(item, "fixturenames", ())


def pytest_configure(config):
    config.addinivalue_line("markers", f"{MARKER}: needs the Stanford models and the Cornell box "
                                       f"(${DATA_ENV}/stanford and ${DATA_ENV}/scenes)")


def pytest_collection_modifyitems(config, items):
    path = _data_dir()
    if _has_data(path):
        return
    left_out = [item for item in items if _needs_data(item)]
    if left_out:
        items[:] = [item for item in items if not _needs_data(item)]
        config.hook.pytest_deselected(items=left_out)
    config.stash[_LEFT_OUT] = (len(left_out), path)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    count, path = config.stash.get(_LEFT_OUT, (0, None))
    if count:
        tests = f"{count} test{'s' if count > 1 else ''}"
        terminalreporter.write_line(f"{tests} of the Stanford models not collected: {path} has no stanford/ and "
                                    f"scenes/; set {DATA_ENV} to the folder holding them to run every test")


@pytest.fixture(scope="session")
def data_dir():
    """The folder holding ``stanford/`` and ``scenes/`` (the tests that ask for it are collected
    only where it has both)."""
    return _data_dir()


@pytest.fixture
def cpu():
    return "cpu"
