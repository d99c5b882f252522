"""``avcbench diagnose``: find what a linear model leaves unexplained in a measurement, name the
physical effect it lacks, add exactly that effect, and report the error before and after.

Modules: :mod:`.fit` (regressor blocks, least squares, free-run prediction), :mod:`.tests_stats`
(residual tests), :mod:`.effects` (candidate augmentations), :mod:`.loop` (the greedy loop and the
:func:`diagnose` entry point), :mod:`.report` (markdown and figures).
"""
from plants.diagnose.loop import Diagnosis, diagnose, min_samples

__all__ = ["Diagnosis", "diagnose", "min_samples"]
