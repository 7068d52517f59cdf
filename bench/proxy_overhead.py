"""Proxy overhead: direct vs through-proxy latency of whole streamed requests, side by side.

A simulated pool (16 SSE chunks 2 ms apart, no TTFT delay) and this load generator share core
0; the proxy runs alone on core 1 (taskset, as in ../shared/docs/proxy-calibration.md). For 1,
32 and 256 concurrent streaming clients, each repeat runs a direct batch and a proxy batch back
to back (alternating which goes first); the reported p50/p99 are medians over the repeats and
``added_*`` the proxy minus direct difference. ``nonstream_max_rps`` is the closed-loop rate of
small non-streaming requests (zero backend delay) through the proxy on its one core.

    .venv/bin/python bench/proxy_overhead.py --json
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import aiohttp

ROOT = Path(__file__).resolve().parents[1]
MODEL = "bench"
LEVELS = (1, 32, 256)
# the load generator drops idle connections before the servers (uvicorn: 5 s) close them, so a
# batch never reuses a connection the server is closing (a ServerDisconnectedError otherwise)
_KEEPALIVE_S = 4.0


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _spawn(args: list[str], core: int | None, nice: int = 0, rt: bool = False) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "daemon", *args]
    if rt and shutil.which("chrt"):
        cmd = ["chrt", "-f", "1", *cmd]
    if core is not None and shutil.which("taskset") and (os.cpu_count() or 1) > core:
        cmd = ["taskset", "-c", str(core), *cmd]

    def boost() -> None:
        if nice:
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, 0, nice)

    return subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, preexec_fn=boost
    )


async def _wait_health(url: str, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    t_end = time.monotonic() + timeout_s
    async with aiohttp.ClientSession() as s:
        while time.monotonic() < t_end:
            if proc.poll() is not None:
                err = proc.stderr.read().decode() if proc.stderr else ""
                raise RuntimeError(f"server exited: {err[-2000:]}")
            try:
                async with s.get(url + "/health") as r:
                    if r.status == 200:
                        return
            except aiohttp.ClientError:
                pass
            await asyncio.sleep(0.1)
    raise RuntimeError(f"{url} not healthy after {timeout_s} s")


def _proxy_args(upstream_port: int, port: int, classifier: str) -> list[str]:
    up = f"a=http://127.0.0.1:{upstream_port}"
    return [
        "proxy",
        "--upstream",
        up,
        "--model",
        MODEL,
        "--port",
        str(port),
        "--classifier",
        classifier,
    ]


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, round(q * (len(xs) - 1))))
    return xs[k]


async def _stream_batch(
    session: aiohttp.ClientSession, url: str, conc: int, per_worker: int, body: bytes
) -> list[float]:
    lat: list[float] = []
    hdr = {"Content-Type": "application/json"}

    async def worker() -> None:
        for _ in range(per_worker):
            t0 = time.perf_counter()
            async with session.post(url, data=body, headers=hdr) as r:
                if r.status != 200:
                    raise RuntimeError(f"status {r.status}: {await r.text()}")
                async for _ in r.content.iter_any():
                    pass
            lat.append(time.perf_counter() - t0)

    await asyncio.gather(*(worker() for _ in range(conc)))
    return lat


async def _rps(session: aiohttp.ClientSession, url: str, conc: int, seconds: float) -> float:
    body = json.dumps({"model": MODEL, "prompt": "hi", "max_tokens": 1}).encode()
    hdr = {"Content-Type": "application/json"}
    done = 0
    t_end = time.perf_counter() + seconds

    async def worker() -> None:
        nonlocal done
        while time.perf_counter() < t_end:
            async with session.post(url, data=body, headers=hdr) as r:
                await r.read()
                if r.status != 200:
                    raise RuntimeError(f"status {r.status}")
            done += 1

    t0 = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(conc)))
    return done / (time.perf_counter() - t0)


async def _bench(
    repeats: int, quick: bool, nice: int, layout: str, rt: bool, classifier: str
) -> dict:
    with_taskset = bool(shutil.which("taskset")) and (os.cpu_count() or 1) >= 2
    if with_taskset:
        os.sched_setaffinity(0, {0})
    proxy_core = 1 if layout == "split" else 0
    applied = 0
    if nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
            applied = nice
        except OSError:
            applied = 0
        # With autogroup scheduling, nice only ranks processes inside one session's group:
        # give the bench its own session and raise that group's weight (best effort).
        with contextlib.suppress(OSError):
            if os.getsid(0) != os.getpid():
                os.setsid()
            Path("/proc/self/autogroup").write_text(str(nice))
    bport, zport, pport = _free_port(), _free_port(), _free_port()
    fixed = ["--timing", "fixed", "--ttft-ms", "0", "--token-ms", "2", "--model", MODEL]
    backend = _spawn(["sim-pool", "--port", str(bport), *fixed], 0, applied)
    # a zero-delay backend for the request-rate test
    zero = ["--timing", "fixed", "--token-ms", "0", "--time-scale", "0", "--model", MODEL]
    zbackend = _spawn(["sim-pool", "--port", str(zport), *zero], 0, applied)
    procs = [backend, zbackend]
    try:
        await _wait_health(f"http://127.0.0.1:{bport}", backend)
        await _wait_health(f"http://127.0.0.1:{zport}", zbackend)
        proxy = _spawn(
            _proxy_args(bport, pport, classifier),
            proxy_core,
            applied,
            rt,
        )
        procs.append(proxy)
        await _wait_health(f"http://127.0.0.1:{pport}", proxy)
        direct = f"http://127.0.0.1:{bport}/v1/completions"
        via = f"http://127.0.0.1:{pport}/v1/completions"
        body = json.dumps({"model": MODEL, "prompt": "hello", "max_tokens": 16, "stream": True})
        out: dict = {
            "taskset": with_taskset,
            "layout": layout,
            "classifier": classifier,
            "batch_window_ms": os.environ.get("COOLSERVE__CLASSIFIER__BATCH_WINDOW_MS"),
            "repeats": repeats,
            "nice": applied,
            "proxy_sched_fifo": rt and bool(shutil.which("chrt")),
            "loadavg_1min_at_start": os.getloadavg()[0],
        }
        conn = aiohttp.TCPConnector(limit=0, keepalive_timeout=_KEEPALIVE_S)
        async with aiohttp.ClientSession(connector=conn) as session:
            await _stream_batch(session, direct, 8, 5, body.encode())  # warm-up
            await _stream_batch(session, via, 8, 5, body.encode())
            for c in LEVELS:
                per_worker = {1: 150, 32: 40, 256: 4}[c] // (3 if quick else 1) or 1
                runs: dict[str, list[tuple[float, float]]] = {"direct": [], "proxy": []}
                for r in range(repeats):
                    order = [("direct", direct), ("proxy", via)]
                    if r % 2:
                        order.reverse()
                    for name, url in order:
                        lat = await _stream_batch(session, url, c, per_worker, body.encode())
                        runs[name].append((_pct(lat, 0.5) * 1e3, _pct(lat, 0.99) * 1e3))
                lvl = {}
                for name in ("direct", "proxy"):
                    lvl[f"{name}_p50_ms"] = round(statistics.median(x[0] for x in runs[name]), 3)
                    lvl[f"{name}_p99_ms"] = round(statistics.median(x[1] for x in runs[name]), 3)
                added50 = [p[0] - d[0] for p, d in zip(runs["proxy"], runs["direct"], strict=True)]
                added99 = [p[1] - d[1] for p, d in zip(runs["proxy"], runs["direct"], strict=True)]
                lvl["added_p50_ms"] = round(statistics.median(added50), 3)
                lvl["added_p99_ms"] = round(statistics.median(added99), 3)
                lvl["requests_per_batch"] = c * per_worker
                out[f"c{c}"] = lvl
        # request rate through the proxy, pointed at the zero-delay backend
        proxy.terminate()
        proxy.wait(10)
        procs.remove(proxy)
        pport2 = _free_port()
        proxy2 = _spawn(
            _proxy_args(zport, pport2, classifier),
            proxy_core,
            applied,
            rt,
        )
        procs.append(proxy2)
        await _wait_health(f"http://127.0.0.1:{pport2}", proxy2)
        secs = 1.5 if quick else 3.0
        conn = aiohttp.TCPConnector(limit=0, keepalive_timeout=_KEEPALIVE_S)
        async with aiohttp.ClientSession(connector=conn) as session:
            via2 = f"http://127.0.0.1:{pport2}/v1/completions"
            await _rps(session, via2, 16, 0.5)  # warm-up
            rps = [await _rps(session, via2, 64, secs) for _ in range(repeats)]
            d = [
                await _rps(session, f"http://127.0.0.1:{zport}/v1/completions", 64, secs)
                for _ in range(max(1, repeats // 2))
            ]
        out["nonstream_max_rps"] = round(statistics.median(rps), 1)
        out["nonstream_direct_rps"] = round(statistics.median(d), 1)
        return out
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (last line)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="fewer requests per batch")
    ap.add_argument(
        "--layout",
        choices=["split", "shared"],
        default="split",
        help="split: proxy alone on core 1 (calibration layout); shared: everything on core 0",
    )
    ap.add_argument(
        "--nice",
        type=int,
        default=0,
        help="scheduling priority of the bench processes (e.g. -10 as root on a shared machine)",
    )
    ap.add_argument(
        "--rt",
        action="store_true",
        help="run the proxy under SCHED_FIFO (chrt -f 1): no waiting behind other tenants",
    )
    ap.add_argument(
        "--classifier",
        choices=["length", "config"],
        default="length",
        help="the proxy's classifier: the inline length fallback (the calibration runs), or the "
        "configured one coolserve run uses (TF-IDF on a worker thread)",
    )
    ap.add_argument(
        "--batch-window-ms",
        type=float,
        default=None,
        help="with --classifier config: the classifier's classifier.batch_window_ms (0: batches "
        "by the worker's pace; default: the configured value)",
    )
    args = ap.parse_args()
    if args.batch_window_ms is not None:  # read by the proxy process through the config's env
        os.environ["COOLSERVE__CLASSIFIER__BATCH_WINDOW_MS"] = str(args.batch_window_ms)
    res = asyncio.run(
        _bench(args.repeats, args.quick, args.nice, args.layout, args.rt, args.classifier)
    )
    if args.json:
        print(json.dumps(res, separators=(",", ":")))
    else:
        for k, v in res.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
