"""Trajectory sets: the padded container and its files, recorded-data loaders, out-of-core chunks,
synthetic shots and the ground truth taken from captures."""
