"""GANHead training: stage-1 data, loop, checkpoints, DDP (``python -m headprep.train``)."""
