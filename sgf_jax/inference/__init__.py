"""Inference: the exported artifact (loader + exporter), depth frames -> meshes."""
