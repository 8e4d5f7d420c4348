"""Facial performance retargeting (spec 05): patch blendshapes, anatomical local model, baselines."""
