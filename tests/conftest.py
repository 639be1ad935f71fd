"""Keep every test off the user's home: rerun, Mesa and MuJoCo caches go to a temp dir."""

import os
import tempfile

_home = tempfile.mkdtemp(prefix="cell-tests-")
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_home, "cache"))
os.environ.setdefault("XDG_CONFIG_HOME", os.path.join(_home, "config"))
os.environ.setdefault("XDG_DATA_HOME", os.path.join(_home, "data"))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RERUN", "off")
