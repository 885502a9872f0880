"""Animation models: the interface (base), NJF deformation (njf) and mesh preparation (prepare)."""
