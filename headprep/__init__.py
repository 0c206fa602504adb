"""headprep: raw textured head scans -> GANHead training data -> a trained GANHead model."""

__version__ = "0.1.0"
