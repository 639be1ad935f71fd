"""cell: a robot grasping cell and its simulation.

This package is kept import-light: `cell.core.errors` is the one module every room may import.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
