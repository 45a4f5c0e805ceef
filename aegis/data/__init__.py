"""Offline data: the in-memory dataset, DSRL's HDF5 format, lookup and the built-in datasets.

A bottom-layer package: it may import `aegis.envs`, `aegis.behavior` (the built-in datasets),
`aegis.oracle.toy` (the toy tasks' data) and the helpers, nothing from `aegis.run` up.
"""

from aegis.data.dataset import KEYS, OfflineDataset

__all__ = ["KEYS", "OfflineDataset"]
