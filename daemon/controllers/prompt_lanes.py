"""Prompt lanes: which pools serve long prompts and which short ones (pure).

Without chunked prefill a pool's decodes stall while it prefills, so a short request that
shares a pool with long prompts waits behind their prefills, and more so at a low clock (a
prefill at 997 MHz is 34-46 % slower, a decode step ~3 %). Splitting the ready pools into a
*long* lane (prompts >= ``threshold_tokens``) and a *short* lane keeps the many short requests,
which set the median latency, clear of that head-of-line blocking at the same clocks and the
same energy (docs/evaluation.md, "Prompt lanes"). Each lane is dispatched by Algorithm 1 among
its own pools; the lanes are sized so each lane's share of the capacity matches its share of the
work (``long_work_share``), measured by the daemon from the jobs it served.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

LONG = "long"
SHORT = "short"


@dataclass(frozen=True)
class LaneSplit:
    """Pools of each lane and the long lane's share of the capacity."""

    long_pools: tuple[str, ...]
    short_pools: tuple[str, ...]
    long_capacity_share: float

    def lane_of_pool(self, pool_id: str) -> str | None:
        if pool_id in self.long_pools:
            return LONG
        if pool_id in self.short_pools:
            return SHORT
        return None


def split_lanes(capacities: Mapping[str, float], long_work_share: float) -> LaneSplit | None:
    """Assign the pools to the two lanes; None when there is nothing to split.

    ``capacities``: pool id -> capacity (tokens/s) of the pools that take jobs. The long lane
    takes the largest pools first (ties: lower id), as many as bring its capacity share closest
    to ``long_work_share`` (ties: fewer pools), with at least one pool in each lane. Needs at
    least two pools with capacity and a share strictly between 0 and 1.
    """
    pools = sorted(
        ((p, float(c)) for p, c in capacities.items() if c > 0), key=lambda x: (-x[1], x[0])
    )
    if len(pools) < 2 or not 0.0 < long_work_share < 1.0:
        return None
    total = sum(c for _, c in pools)
    best_k, best_err, acc = 1, float("inf"), 0.0
    for k in range(1, len(pools)):
        acc += pools[k - 1][1]
        err = abs(acc / total - long_work_share)
        if err < best_err - 1e-12:
            best_k, best_err = k, err
    long_ids = tuple(sorted(p for p, _ in pools[:best_k]))
    short_ids = tuple(sorted(p for p, _ in pools[best_k:]))
    share = sum(c for _, c in pools[:best_k]) / total
    return LaneSplit(long_ids, short_ids, share)


def one_lane_reason(
    capacities: Mapping[str, float], long_work_share: float, threshold_tokens: int
) -> str:
    """Why :func:`split_lanes` gives no split for these inputs (its ``capacities``, tokens/s,
    and ``long_work_share``, 0..1): fewer than two pools, or a share of 0 or 1."""
    n = sum(1 for c in capacities.values() if c > 0)
    if n < 2:
        return f"{n} ready pool{'' if n == 1 else 's'}, fewer than two: one lane"
    which = "no" if long_work_share <= 0.0 else "every"
    return (
        f"long-prompt share of the work {long_work_share:g} ({which} prompt >= "
        f"{threshold_tokens} tokens): one lane over the {n} ready pools"
    )


def prompt_lane(prompt_tokens: float, threshold_tokens: int) -> str:
    """The lane of a request with ``prompt_tokens`` prompt tokens."""
    return LONG if prompt_tokens >= threshold_tokens else SHORT


def job_work(prompt_tokens, generated_tokens, gen_token_weight: float):
    """A job's share of a pool's time in prompt-token units: prompt + weight x generated
    (numbers or numpy arrays)."""
    return prompt_tokens + gen_token_weight * generated_tokens
