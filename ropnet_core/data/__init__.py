"""Datasets: the ModelNet40 HDF5 layout, procedural shapes and the pair protocol."""
