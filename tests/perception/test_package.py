"""The perception package's surface: what `from perception import ...` gives, and what it costs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def test_package_exports_load_lazily() -> None:
    """`import perception` pulls no torch; GraspRect and Detection come without it, GraspDetector with it."""
    code = (
        "import sys, perception, perception.config\n"
        "assert 'torch' not in sys.modules, 'import perception pulled torch'\n"
        "from perception import Detection, GraspRect\n"
        "assert 'torch' not in sys.modules, 'GraspRect/Detection pulled torch'\n"
        "assert GraspRect(1, 2, 0.3, 4, 5).x == 1 and Detection.__name__ == 'Detection'\n"
        "from perception import GraspDetector\n"
        "assert 'torch' in sys.modules and GraspDetector.__module__ == 'perception.detector'\n"
        "try:\n"
        "    perception.Nope\n"
        "except AttributeError as e:\n"
        "    assert 'Nope' in str(e)\n"
        "else:\n"
        "    raise SystemExit('no AttributeError')\n"
    )
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
