"""Examples: the library used from a TorchRL user's own scripts."""
