"""tasks room of the cell."""
