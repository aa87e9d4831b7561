"""Synthetic data: a headless renderer (pybullet TinyRenderer), assets, object splits, datasets."""
