"""Ports for tests that start servers on a backend's consecutive ports."""

from __future__ import annotations

import random
import socket
from pathlib import Path


def ephemeral_low() -> int:
    """Lowest port of the kernel's ephemeral range (where bind(0) and connect() draw from)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_base_port(n: int = 4) -> int:
    """n consecutive free ports below the ephemeral range, for a backend's ``base_port``. Servers
    and clients open their own sockets from that range (vLLM's engine-core ones, every
    connect()), so a base port drawn by bind(0) can find base + 1 taken a moment later: pool b
    "address already in use" (seventh session, real vLLM; sixteenth, the sim-pool stand-in)."""
    hi = ephemeral_low() - n
    lo = max(1024, hi - 12000)
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(lo, hi)
        ok = True
        for p in range(base, base + n):
            t = socket.socket()
            try:
                t.bind(("127.0.0.1", p))
            except OSError:
                ok = False
            finally:
                t.close()
            if not ok:
                break
        if ok:
            return base
    raise RuntimeError(f"no {n} free consecutive ports in {lo}..{hi + n}")
