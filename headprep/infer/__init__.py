"""Inference on a trained model: generate, animate, fit-scan, evaluate (paper Table 2)."""
