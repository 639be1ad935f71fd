"""Keep every test off the user's home: rerun, Mesa and MuJoCo caches and user calibrations go to a temp
dir (set unconditionally, so a developer's own XDG folders are never written by a test)."""

import os
import tempfile

_home = tempfile.mkdtemp(prefix="cell-tests-")
os.environ["XDG_CACHE_HOME"] = os.path.join(_home, "cache")
os.environ["XDG_CONFIG_HOME"] = os.path.join(_home, "config")
os.environ["XDG_DATA_HOME"] = os.path.join(_home, "data")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RERUN", "off")
