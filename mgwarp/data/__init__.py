"""Demos on disk (HDF5 episodes) and the training dataset."""
