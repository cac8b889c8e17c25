"""quaketag's numeric chain: a pure library over numpy arrays (no service imports)."""
