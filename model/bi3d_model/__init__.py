"""Bi3D networks, serving-graph export, checkpoint conversion, reference pipeline, training and evaluation."""
