"""Smart switch: place a target pool mix on concrete GPUs with the fewest moves, as an ordered plan.

A TP_m pool occupies an aligned block of m GPUs inside one server (local offsets multiple of m),
the NVLink-friendly layout. GPU index = server * gpus_per_server + local index. The plan keeps
every running pool it can, starts new pools only on idle GPUs, and drains before it stops:

1. larger modes first, keep running pools of the mode (on active servers, well formed) up to the
   target; when more run than needed, keep those on the most crowded servers (consolidation);
2. place each missing pool on the free aligned block that (a) displaces the fewest running pools
   still needed, (b) has the fewest busy GPUs (no staging), (c) lies on the most filled server,
   (d) comes first by GPU index;
3. order the steps: starts on idle GPUs, then for each remaining start drain-stop the pools in its
   way and start it, then drain-stop every other pool not kept.

When every mode divides the next larger one and the server size (2/4/8 on 8-GPU servers), step 2
always succeeds if the target fits the active GPUs (aligned-block, buddy-allocator argument).
Pure and deterministic: same input, same plan.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

from adapters.serving.base import PoolSpec

PoolLike = PoolSpec | tuple[str, int, Sequence[int]]


@dataclass(frozen=True, slots=True)
class PlanStep:
    kind: Literal["start", "drain_stop"]
    pool: PoolSpec


@dataclass(frozen=True, slots=True)
class SwitchPlan:
    """Ordered steps the serving adapter executes; ``final_pools`` is the layout afterwards."""

    steps: list[PlanStep]
    keep: list[PoolSpec]
    final_pools: list[PoolSpec]
    feasible: bool = True
    reason: str = ""
    unplaced: dict[int, int] = field(default_factory=dict)  # tp -> pools that found no block

    @property
    def starts(self) -> list[PoolSpec]:
        return [s.pool for s in self.steps if s.kind == "start"]

    @property
    def stops(self) -> list[PoolSpec]:
        return [s.pool for s in self.steps if s.kind == "drain_stop"]

    @property
    def final_counts(self) -> dict[int, int]:
        out: dict[int, int] = {}
        for p in self.final_pools:
            out[p.tp] = out.get(p.tp, 0) + 1
        return out


def _as_spec(p: PoolLike, gps: int) -> PoolSpec:
    if isinstance(p, PoolSpec):
        return p
    pool_id, tp, gpus = p
    g = tuple(int(i) for i in gpus)
    return PoolSpec(pool_id=str(pool_id), tp=int(tp), gpu_indices=g, server=g[0] // gps if g else 0)


def _well_formed(p: PoolSpec, gps: int, n_gpus: int | None) -> bool:
    g = p.gpu_indices
    if p.tp < 1 or gps % p.tp or len(g) != p.tp:
        return False
    start = g[0]
    if g != tuple(range(start, start + p.tp)) or (start % gps) % p.tp:
        return False
    if n_gpus is not None and (start < 0 or start + p.tp > n_gpus):
        return False
    return p.server == start // gps


def plan_switch(
    current: Sequence[PoolLike],
    target_counts: Mapping[int, int],
    active_servers: Iterable[int],
    gpus_per_server: int,
    n_servers: int | None = None,
) -> SwitchPlan:
    """Plan the move from the ``current`` pools to ``target_counts`` (tp -> pools).

    ``current``: PoolSpecs or (pool_id, tp, gpu_indices) tuples. ``active_servers``: servers that
    stay on (from sizing); pools elsewhere are drained and stopped, new pools land only there.
    """
    gps = int(gpus_per_server)
    if gps < 1:
        raise ValueError(f"gpus_per_server must be >= 1, got {gps}")
    n_gpus = None if n_servers is None else n_servers * gps
    active = sorted({int(s) for s in active_servers})
    if n_servers is not None and any(s < 0 or s >= n_servers for s in active):
        raise ValueError(f"active_servers {active} outside 0..{n_servers - 1}")
    target = {int(m): int(n) for m, n in target_counts.items() if int(n) > 0}
    if any(n < 0 for n in target_counts.values()):
        raise ValueError(f"target counts must be >= 0, got {dict(target_counts)}")
    specs = sorted((_as_spec(p, gps) for p in current), key=lambda p: (p.gpu_indices, p.pool_id))
    ids = [p.pool_id for p in specs]
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate pool ids among the current pools: {ids}")

    # Which running pool holds each GPU; overlapping pools are not keepable.
    holder: dict[int, list[PoolSpec]] = {}
    for p in specs:
        for g in p.gpu_indices:
            holder.setdefault(g, []).append(p)
    overlapping = {q.pool_id for ps in holder.values() if len(ps) > 1 for q in ps}
    active_set = set(active)
    keepable = [
        p
        for p in specs
        if p.tp in target
        and p.pool_id not in overlapping
        and _well_formed(p, gps, n_gpus)
        and p.server in active_set
    ]

    keepable_ids = {p.pool_id for p in keepable}
    claimed: dict[int, str] = {}  # GPU -> key of the kept/new pool that will hold it
    kept: list[PoolSpec] = []
    new_blocks: list[tuple[int, int]] = []  # (tp, first GPU)
    unplaced: dict[int, int] = {}
    displaced: set[str] = set()

    def claimed_on(server: int) -> int:
        return sum(1 for g in claimed if g // gps == server)

    def busy_on(server: int) -> int:
        return sum(1 for g in holder if g // gps == server)

    def slack(m: int) -> int:
        left = sum(1 for p in keepable if p.tp == m and p.pool_id not in displaced)
        return max(0, left - target.get(m, 0))

    for m in sorted(target, reverse=True):
        avail = [
            p
            for p in keepable
            if p.tp == m
            and p.pool_id not in displaced
            and not any(g in claimed for g in p.gpu_indices)
        ]
        avail.sort(key=lambda p: (-claimed_on(p.server), -busy_on(p.server), p.gpu_indices[0]))
        for p in avail[: target[m]]:
            kept.append(p)
            for g in p.gpu_indices:
                claimed[g] = p.pool_id
        need = target[m] - min(len(avail), target[m])
        if gps % m:
            if need:
                unplaced[m] = need
            continue
        for _ in range(need):
            best: tuple[tuple[int, int, int, int], int] | None = None
            for s in active:
                for off in range(0, gps, m):
                    start = s * gps + off
                    block = range(start, start + m)
                    if any(g in claimed for g in block):
                        continue
                    hit = {q.pool_id: q for g in block for q in holder.get(g, [])}
                    hit_keep = [
                        q
                        for q in hit.values()
                        if q.pool_id in keepable_ids and q.pool_id not in displaced
                    ]
                    cost = 0
                    for k in {q.tp for q in hit_keep}:
                        cost += max(0, sum(1 for q in hit_keep if q.tp == k) - slack(k))
                    busy = sum(1 for g in block if g in holder)
                    key = (cost, busy, -claimed_on(s), start)
                    if best is None or key < best[0]:
                        best = (key, start)
            if best is None:
                unplaced[m] = unplaced.get(m, 0) + 1
                continue
            start = best[1]
            for g in range(start, start + m):
                claimed[g] = f"new:{m}:{start}"
                for q in holder.get(g, []):
                    displaced.add(q.pool_id)
            new_blocks.append((m, start))

    kept_ids = {p.pool_id for p in kept}
    used_ids = set(ids)
    new_specs: list[PoolSpec] = []
    for m, start in sorted(new_blocks, key=lambda b: b[1]):
        base = f"tp{m}-s{start // gps}-g{start % gps}"
        pid, n = base, 1
        while pid in used_ids:
            n += 1
            pid = f"{base}-r{n}"
        used_ids.add(pid)
        new_specs.append(PoolSpec(pid, m, tuple(range(start, start + m)), start // gps))

    to_stop = [p for p in specs if p.pool_id not in kept_ids]
    stopped: set[str] = set()
    steps: list[PlanStep] = []
    blocked: list[tuple[PoolSpec, list[PoolSpec]]] = []
    for spec in new_specs:
        blockers = sorted(
            {q.pool_id: q for g in spec.gpu_indices for q in holder.get(g, [])}.values(),
            key=lambda q: (q.gpu_indices, q.pool_id),
        )
        if blockers:
            blocked.append((spec, blockers))
        else:
            steps.append(PlanStep("start", spec))
    for spec, blockers in blocked:
        for q in blockers:
            if q.pool_id not in stopped:
                steps.append(PlanStep("drain_stop", q))
                stopped.add(q.pool_id)
        steps.append(PlanStep("start", spec))
    for q in to_stop:
        if q.pool_id not in stopped:
            steps.append(PlanStep("drain_stop", q))
            stopped.add(q.pool_id)

    keep_sorted = sorted(kept, key=lambda p: p.gpu_indices[0])
    final = sorted(keep_sorted + new_specs, key=lambda p: p.gpu_indices[0])
    if unplaced:
        reason = (
            f"could not place {unplaced} (tp -> pools) on the {len(active) * gps} GPUs of "
            f"active servers {active}"
        )
    else:
        reason = (
            f"keep {len(kept)}, start {len(new_specs)}, stop {len(to_stop)}"
            f" ({len(blocked)} start(s) staged behind drains)"
        )
    return SwitchPlan(
        steps=steps,
        keep=keep_sorted,
        final_pools=final,
        feasible=not unplaced,
        reason=reason,
        unplaced=unplaced,
    )


def stops_serving(plan: SwitchPlan, current: Sequence[PoolLike]) -> bool:
    """True when running ``plan`` (as the executor does: consecutive steps of one kind
    together) would drain every pool of ``current`` before a start that follows: the rack
    serves nothing until that new pool is up. Staged starts need idle GPUs or other pools."""
    serving = {p.pool_id if isinstance(p, PoolSpec) else str(p[0]) for p in current}
    if not serving:
        return False  # nothing serves yet: starting is all there is
    steps = plan.steps
    for i, step in enumerate(steps):
        if step.kind == "start":
            serving.add(step.pool.pool_id)
            continue
        serving.discard(step.pool.pool_id)
        group_ends = i + 1 == len(steps) or steps[i + 1].kind != "drain_stop"
        if group_ends and not serving and any(s.kind == "start" for s in steps[i + 1 :]):
            return True
    return False


def without_drains_of(plan: SwitchPlan, pinned: set[str]) -> SwitchPlan:
    """``plan`` without draining the ``pinned`` pools: their drain steps, the starts that need
    their GPUs, and the drains that only made room for those starts are dropped; the rest is
    kept in order (pools elsewhere still move)."""
    drains = [s.pool for s in plan.steps if s.kind == "drain_stop"]
    if not any(p.pool_id in pinned for p in drains):
        return plan
    held = {g for p in drains if p.pool_id in pinned for g in p.gpu_indices}
    dropped = [s.pool for s in plan.steps if s.kind == "start" and held & set(s.pool.gpu_indices)]
    room = {g for p in dropped for g in p.gpu_indices}  # GPUs the dropped starts needed
    stay = [p for p in drains if p.pool_id in pinned or room & set(p.gpu_indices)]
    stay_ids = {p.pool_id for p in stay}
    drop_ids = {p.pool_id for p in dropped}
    steps = [
        s
        for s in plan.steps
        if s.pool.pool_id not in (stay_ids if s.kind == "drain_stop" else drop_ids)
    ]
    final = [p for p in plan.final_pools if p.pool_id not in drop_ids] + stay
    keep = plan.keep + stay
    return SwitchPlan(
        steps,
        sorted(keep, key=lambda p: p.gpu_indices[0]),
        sorted(final, key=lambda p: p.gpu_indices[0]),
        plan.feasible,
        plan.reason,
        dict(plan.unplaced),
    )


def expected_drain_s(in_flight: int, finished: int, served_s: float) -> float | None:
    """Seconds a pool needs to finish its ``in_flight`` jobs at the rate it has finished jobs
    (``finished`` over the ``served_s`` it has been serving); None before a minute of serving
    or a first finished job (no rate to judge by)."""
    if in_flight <= 0:
        return 0.0
    if finished <= 0 or served_s < 60.0:
        return None
    return in_flight * served_s / finished
