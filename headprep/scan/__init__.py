"""Scans as files: loading meshes and textures, manifests, units, path checks."""
