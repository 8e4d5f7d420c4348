"""Facial performance retargeting (thesis Sec. 4.2): patch blendshapes, anatomical local model, baselines."""
