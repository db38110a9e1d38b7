"""Pure functions from results to pandas tables and matplotlib figures (no I/O beyond saving)."""
