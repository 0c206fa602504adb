"""GANHead model: components, fields, the deformer (C, D, Broyden inverse), wiring and losses."""
