"""Evaluation: paper metrics, official HO-3D / DexYCB scores, submissions, pictures."""
