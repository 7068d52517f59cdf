"""Job classifier: P(S/M/L) of a request's generated length (docs/predictors.md).

Entry points: :func:`daemon.classify.factory.build_classifier` (the proxy's async classifier),
:class:`daemon.classify.interface.ClassProbs`, :class:`daemon.classify.features.RequestFeatures`,
:class:`daemon.classify.reclassify.Reclassifier`, and
:func:`daemon.classify.confusion.measured_confusion` (for the dry run). torch is imported only by
the transformer path.
"""

from daemon.classify.confusion import DEFAULT_CONFUSION, measured_confusion
from daemon.classify.features import RequestFeatures
from daemon.classify.interface import AsyncClassifier, ClassProbs, RequestClassifier
from daemon.classify.reclassify import Reclassifier, outgrown_class

__all__ = [
    "DEFAULT_CONFUSION",
    "AsyncClassifier",
    "ClassProbs",
    "Reclassifier",
    "RequestClassifier",
    "RequestFeatures",
    "measured_confusion",
    "outgrown_class",
]
