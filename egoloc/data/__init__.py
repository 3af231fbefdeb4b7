"""Data: Ego4D records and JSON I/O, clip frames, dataset manifests, VQ2D training samples,
and the synthetic world."""
