"""The demo: stand-in FLAME heads with their truth, textures, and the end-to-end demo run."""
