"""Demonstration datasets in LIBERO's HDF5 layout: generation, loading, validation."""

from t2s.data.hdf5 import Demo, DemoFile, FileMeta, find_demo_files

__all__ = ["Demo", "DemoFile", "FileMeta", "find_demo_files"]
