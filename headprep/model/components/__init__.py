"""Network building blocks (``get_out_dim()`` modules): MLP, encodings, 3D style generator."""
