"""The OpenAI-compatible proxy in front of the serving pools (see docs/proxy.md)."""

from daemon.proxy.app import ProxyApp, create_app
from daemon.proxy.classifier import (
    AsyncClassifierAdapter,
    ClassifyRequest,
    ClassPrediction,
    LengthClassifier,
    RequestClassifier,
    classifier_from_config,
)
from daemon.proxy.records import Recorder, RequestRecord
from daemon.proxy.router import (
    Admission,
    ClockRequester,
    DispatchRouter,
    JobInfo,
    JobRouter,
    NoPoolAvailable,
    PoolRoute,
)

__all__ = [
    "Admission",
    "AsyncClassifierAdapter",
    "ClassPrediction",
    "ClassifyRequest",
    "ClockRequester",
    "DispatchRouter",
    "JobInfo",
    "JobRouter",
    "LengthClassifier",
    "NoPoolAvailable",
    "PoolRoute",
    "ProxyApp",
    "Recorder",
    "RequestClassifier",
    "RequestRecord",
    "classifier_from_config",
    "create_app",
]
