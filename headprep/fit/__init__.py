"""FLAME-to-scan fitting: similarity alignment, correspondences, the staged non-rigid
solver, QA images and the GANHead parameter export (used by ``stages/fit_flame.py``)."""
