"""FLAME: model data, pure-torch LBS, the safe loader for the real files, the stand-in, and the
``[flame]`` config section (:mod:`headprep.flame.config`, importable without torch)."""
