"""Offline data: the in-memory dataset, DSRL's HDF5 format, lookup and the built-in datasets."""

from aegis.data.dataset import KEYS, OfflineDataset

__all__ = ["KEYS", "OfflineDataset"]
