"""Data layer: readers that convert datasets to the scene index, label decoding, poses, windows."""
