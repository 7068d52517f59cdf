"""Scrape a vLLM (or simulated) pool's Prometheus ``/metrics`` into :class:`PoolStats`.

Families are summed over their label sets (one per engine / model), except the KV-cache
usage, which is the maximum over engines (the fullest engine is the one that preempts).
``vllm:kv_cache_usage_perc`` is a fraction in [0, 1] despite its name; vLLM before 0.10 called
it ``vllm:gpu_cache_usage_perc``.
"""

from __future__ import annotations

import aiohttp
from prometheus_client.parser import text_string_to_metric_families

from adapters.serving.base import PoolStats, ServingError

_SUM = {
    "vllm:num_requests_running": "running",
    "vllm:num_requests_waiting": "waiting",
    "vllm:prompt_tokens_total": "prompt_tokens_total",
    "vllm:generation_tokens_total": "generation_tokens_total",
}
_KV = ("vllm:kv_cache_usage_perc", "vllm:gpu_cache_usage_perc")


def parse_vllm_metrics(text: str) -> PoolStats:
    """Prometheus text exposition -> :class:`PoolStats` (missing families read as 0)."""
    stats = PoolStats()
    kv: dict[str, float] = {}
    try:
        families = list(text_string_to_metric_families(text))
    except ValueError as e:
        raise ServingError(f"cannot parse /metrics: {e}") from None
    for fam in families:
        for s in fam.samples:
            attr = _SUM.get(s.name)
            if attr is not None:
                setattr(stats, attr, getattr(stats, attr) + float(s.value))
            elif s.name in _KV:
                kv[s.name] = max(kv.get(s.name, 0.0), float(s.value))
    for name in _KV:
        if name in kv:
            stats.kv_cache_usage_frac = kv[name]
            break
    return stats


async def scrape_pool(
    session: aiohttp.ClientSession, base_url: str, timeout_s: float = 5.0
) -> PoolStats:
    """GET ``base_url/metrics`` and parse it; raises ServingError when unreachable."""
    try:
        async with session.get(
            base_url + "/metrics", timeout=aiohttp.ClientTimeout(total=timeout_s)
        ) as r:
            if r.status != 200:
                raise ServingError(f"{base_url}/metrics answered {r.status}")
            text = await r.text()
    except (aiohttp.ClientError, TimeoutError) as e:
        raise ServingError(f"cannot scrape {base_url}/metrics: {type(e).__name__}: {e}") from None
    return parse_vllm_metrics(text)
