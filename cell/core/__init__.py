"""The ground floor: what every room may import, importing no room itself.

- `cell.core.errors`: the exception tree rooted at `CellError`.
- `cell.core.validate`: the one config-field validator (`ConfigSection`, `from_data`, `to_data`).
- `cell.core.geometry`: rotations, SE3 <-> 4x4 conversion, look-at, cubic Hermite interpolation.
- `cell.core.provenance`: the versions recorded beside every run, checkpoint and calibration.
"""
