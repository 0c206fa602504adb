"""FLAME-to-scan fitting: similarity alignment, correspondences, the staged non-rigid solver,
QA images and the GANHead parameter conversion. A fit returns a :class:`~headprep.fit.result.FitResult`;
the ``fit-flame`` stage (``stages/fit_flame.py``) stores it as its Output (nothing here knows the stage)."""
