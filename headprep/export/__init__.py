"""GANHead-format interchange: export of fits and samples, import of the authors' fits."""
