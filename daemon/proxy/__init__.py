"""The OpenAI-compatible proxy in front of the serving pools (see docs/proxy.md)."""

from daemon.proxy.app import ProxyApp, create_app
from daemon.proxy.classifier import (
    ClassifyRequest,
    ClassPrediction,
    LengthClassifier,
    RequestClassifier,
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
    "create_app",
]
