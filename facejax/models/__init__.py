"""Models of the thesis, one file each, as frozen Config + pure init/apply/loss functions."""
