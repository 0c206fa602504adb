"""Pictures: the GL/ray-cast render back-ends, the orthographic rasteriser, the dlib wrapper, QA drawing."""
