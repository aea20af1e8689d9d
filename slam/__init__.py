"""Smoothing pipelines on real and simulated data, built on the ``factors`` GTSAM plugin."""
