"""Keep every test off the user's home: rerun, Mesa and MuJoCo caches and user calibrations go to a temp
dir (set unconditionally, so a developer's own XDG folders are never written by a test)."""

import os
import signal
import tempfile

import pytest

_home = tempfile.mkdtemp(prefix="cell-tests-")
os.environ["XDG_CACHE_HOME"] = os.path.join(_home, "cache")
os.environ["XDG_CONFIG_HOME"] = os.path.join(_home, "config")
os.environ["XDG_DATA_HOME"] = os.path.join(_home, "data")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RERUN", "off")


@pytest.fixture(autouse=True)
def _default_sigint():
    """Every test starts and ends with Python's own Ctrl-C handler, as a fresh `cell` process has."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, signal.default_int_handler)
