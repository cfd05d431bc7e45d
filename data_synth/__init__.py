"""Synthetic datasets of rendered spheres with known ground truth (``python -m data_synth``)."""
