"""Per-client history of observed output lengths, learned online from the responses the proxy
sees, blended with the text model.

Each client keeps exponentially decayed counts ``c_k`` of its finished responses' generated-length
classes (decay ``decay`` per new observation, so a client that changes behaviour is followed; the
effective memory is ``1 / (1 - decay)`` responses). Its history distribution is the
Dirichlet-smoothed share ``h_k = (c_k + a * p_k) / (n + a)`` with the text model's probabilities
``p`` as the prior (``a = prior_weight``, ``n = sum c``). The blend is

    q = (1 - w) * p + w * h,    w = n / (n + k_half),

so a client seen ``k_half`` times gets half weight, a new client none, and a client with a long,
consistent history is predicted mostly from it. Bounded memory: at most ``max_clients`` clients,
least recently seen dropped first.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict

import numpy as np

from daemon.job_classes import DEFAULT_THRESHOLDS, ClassThresholds, generated_class

_MAX_ID_CHARS = 128  # a longer client id is kept as its SHA-256 (memory per client bounded)


def _key(client_id: str) -> str:
    """The history key of a client id: itself, or its digest when it is long (the OpenAI
    ``user`` field may be megabytes: 10,000 such clients were tens of GB)."""
    if len(client_id) <= _MAX_ID_CHARS:
        return client_id
    return "sha256:" + hashlib.sha256(client_id.encode("utf-8", "surrogatepass")).hexdigest()


class ClientHistory:
    def __init__(
        self,
        k_half: float = 4.0,
        decay: float = 0.98,
        prior_weight: float = 1.0,
        max_clients: int = 10_000,
        thresholds: ClassThresholds = DEFAULT_THRESHOLDS,
    ) -> None:
        if k_half <= 0 or not 0.0 < decay <= 1.0 or prior_weight < 0 or max_clients < 1:
            raise ValueError("need k_half > 0, 0 < decay <= 1, prior_weight >= 0, max_clients >= 1")
        self.k_half = k_half
        self.decay = decay
        self.prior_weight = prior_weight
        self.max_clients = max_clients
        self.thresholds = thresholds
        self._counts: OrderedDict[str, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def observe(self, client_id: str, generated_tokens: int) -> None:
        """Record one finished response of ``generated_tokens`` tokens for ``client_id``."""
        k = int(generated_class(int(generated_tokens), self.thresholds))
        client_id = _key(client_id)
        with self._lock:
            c = self._counts.pop(client_id, None)
            c = np.zeros(3) if c is None else c * self.decay
            c[k] += 1.0
            self._counts[client_id] = c
            while len(self._counts) > self.max_clients:
                self._counts.popitem(last=False)

    def counts(self, client_id: str) -> np.ndarray:
        client_id = _key(client_id)
        with self._lock:
            c = self._counts.get(client_id)
            return np.zeros(3) if c is None else c.copy()

    def weight(self, client_id: str) -> float:
        n = float(self.counts(client_id).sum())
        return n / (n + self.k_half)

    def blend(self, client_id: str, p: np.ndarray) -> np.ndarray:
        """Blend text-model probabilities ``p`` with the client's history; ``p`` if none."""
        c = self.counts(client_id)
        n = float(c.sum())
        if n <= 0:
            return p
        h = (c + self.prior_weight * p) / (n + self.prior_weight)
        w = n / (n + self.k_half)
        return (1.0 - w) * p + w * h

    def __len__(self) -> int:
        return len(self._counts)
