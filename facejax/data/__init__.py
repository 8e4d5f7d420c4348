"""Datasets: the procedural SynthFaceDB and loaders for real face datasets."""
