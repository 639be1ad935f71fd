"""perception room of the cell."""
