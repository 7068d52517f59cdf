"""``coolserve proxy`` (the OpenAI-compatible proxy) and ``coolserve sim-pool`` (a simulated pool).

``coolserve proxy --upstream a=http://127.0.0.1:8101@2`` fronts running OpenAI-compatible
servers (each one pool; ``@TP`` sets its TP degree, the dispatch weight is its TP unless
``#capacity`` is given, e.g. ``a=http://h:8101@2#1200``). ``--start TP:GPUS`` (repeatable)
starts pools with the configured serving backend (``serving.backend``: sim or vllm) instead.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal

from daemon.config import load_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("proxy", help="run the OpenAI-compatible proxy in front of serving pools")
    p.add_argument("--host", default=None, help="listen address (default: proxy.host)")
    p.add_argument("--port", type=int, default=None, help="listen port (default: proxy.port)")
    p.add_argument(
        "--upstream",
        action="append",
        default=[],
        metavar="ID=URL[@TP][#CAPACITY]",
        help="a running OpenAI-compatible pool server (repeatable)",
    )
    p.add_argument(
        "--start",
        action="append",
        default=[],
        metavar="TP:GPUS",
        help="start a pool with the configured backend, e.g. 2:0,1 (repeatable)",
    )
    p.add_argument(
        "--model",
        action="append",
        default=[],
        help="served model name (repeatable; default: serving.served_model_name)",
    )
    p.add_argument(
        "--classifier",
        choices=["config", "length"],
        default="config",
        help="config: the configured classifier (daemon.classify); length: the inline fallback",
    )
    p.add_argument("--log-level", default="warning")
    p.set_defaults(func=run_proxy)

    s = sub.add_parser("sim-pool", help="run a simulated OpenAI-compatible pool server")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, required=True)
    s.add_argument("--model", default=None, help="default: serving.served_model_name")
    s.add_argument("--timing", choices=["fixed", "model"], default="model")
    s.add_argument("--tp", type=int, default=1, help="TP degree (model timing)")
    s.add_argument("--clock-mhz", type=float, default=1530.0, help="GPU clock (model timing)")
    s.add_argument("--ttft-ms", type=float, default=0.0, help="first-token delay (fixed timing)")
    s.add_argument("--token-ms", type=float, default=2.0, help="inter-token delay (fixed timing)")
    s.add_argument("--time-scale", type=float, default=1.0, help="multiplies every delay")
    s.add_argument("--default-max-tokens", type=int, default=16)
    s.add_argument(
        "--max-num-seqs",
        type=int,
        default=None,
        help="requests running at once; more wait (default: no limit)",
    )
    s.add_argument("--log-level", default="warning")
    s.set_defaults(func=run_sim_pool)


def parse_upstream(text: str) -> tuple[str, str, int, float | None]:
    """``ID=URL[@TP][#CAPACITY]`` -> (pool_id, base_url, tp, capacity or None)."""
    from daemon.cli import CommandError

    pid, sep, rest = text.partition("=")
    if not sep or not pid or not rest.startswith(("http://", "https://")):
        raise CommandError(f"--upstream {text!r}: expected ID=http://HOST:PORT[@TP][#CAPACITY]")
    cap = None
    if "#" in rest:
        rest, c = rest.rsplit("#", 1)
        try:
            cap = float(c)
        except ValueError:
            raise CommandError(f"--upstream {text!r}: capacity {c!r} is not a number") from None
        if cap <= 0:
            raise CommandError(f"--upstream {text!r}: capacity must be > 0")
    tp = 1
    tail = rest.rsplit("@", 1)
    if len(tail) == 2 and tail[1].isdigit():
        rest, tp = tail[0], int(tail[1])
        if tp < 1:
            raise CommandError(f"--upstream {text!r}: TP must be >= 1")
    return pid, rest.rstrip("/"), tp, cap


def parse_start(text: str, index: int) -> tuple[str, int, tuple[int, ...]]:
    """``TP:GPUS`` (``2:0,1``) -> (pool_id, tp, gpu indices)."""
    from daemon.cli import CommandError

    tp_s, sep, gpus_s = text.partition(":")
    try:
        tp = int(tp_s)
        gpus = tuple(int(g) for g in gpus_s.split(",") if g != "") if sep else ()
    except ValueError:
        raise CommandError(f"--start {text!r}: expected TP:GPU,GPU,... e.g. 2:0,1") from None
    if tp < 1 or len(gpus) != tp:
        raise CommandError(f"--start {text!r}: TP {tp} needs exactly {tp} GPU indices")
    return f"pool{index}-tp{tp}", tp, gpus


def run_proxy(args: argparse.Namespace) -> int:
    from daemon.cli import CommandError
    from daemon.proxy import (
        DispatchRouter,
        LengthClassifier,
        PoolRoute,
        classifier_from_config,
        create_app,
    )
    from daemon.proxy.server import run

    cfg = load_config(args.config)
    host = args.host or cfg.proxy.host
    port = args.port or cfg.proxy.port
    models = args.model or [cfg.serving.served_model_name]
    if not args.upstream and not args.start:
        raise CommandError("give at least one --upstream ID=URL or --start TP:GPUS")
    router = DispatchRouter(exclude_for_s=cfg.proxy.exclude_for_s)
    for text in args.upstream:
        pid, url, tp, cap = parse_upstream(text)
        router.add_pool(PoolRoute(pid, url, tp, cap if cap is not None else float(tp)))
    if args.classifier == "length":
        classifier = LengthClassifier(cfg.proxy.expected_gen_tokens, cfg.classes)
    else:
        classifier = classifier_from_config(
            cfg.classifier, cfg.classes, cfg.proxy.expected_gen_tokens
        )
    if not args.start:
        app = create_app(router, models, classifier=classifier, config=cfg.proxy)
        run(app, host, port, args.log_level)
        return 0
    starts = [parse_start(t, i) for i, t in enumerate(args.start)]
    asyncio.run(_serve_with_pools(cfg, router, models, starts, host, port, classifier))
    return 0


async def _serve_with_pools(cfg, router, models, starts, host, port, classifier) -> None:
    from adapters.serving.base import PoolSpec
    from adapters.serving.pool_manager import PoolManager, backend_from_config
    from daemon.proxy import create_app
    from daemon.proxy.server import ServerHandle

    backend = backend_from_config(cfg.serving)
    manager = PoolManager(backend, router, cfg.serving)
    app = create_app(router, models, classifier=classifier, config=cfg.proxy)
    server = await ServerHandle(app, host, port).start()
    print(f"coolserve proxy on {server.url}; starting {len(starts)} pool(s)", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    try:
        specs = [PoolSpec(pid, tp, gpus) for pid, tp, gpus in starts]
        await manager.start_pools(specs)
        print("pools ready: " + ", ".join(router.accepting()), flush=True)
        await stop.wait()
    finally:
        await server.stop()
        await manager.close()
        await app.shutdown()


def run_sim_pool(args: argparse.Namespace) -> int:
    from adapters.serving.sim_server import FixedTiming, ModelTiming, SimPoolApp, SimPoolConfig
    from daemon.proxy.server import run

    cfg = load_config(args.config)
    timing = (
        FixedTiming(args.ttft_ms / 1000.0, args.token_ms / 1000.0)
        if args.timing == "fixed"
        else ModelTiming(tp=args.tp, clock_mhz=args.clock_mhz)
    )
    app = SimPoolApp(
        SimPoolConfig(
            model=args.model or cfg.serving.served_model_name,
            timing=timing,
            time_scale=args.time_scale,
            default_max_tokens=args.default_max_tokens,
            max_num_seqs=args.max_num_seqs,
        )
    )
    run(app, args.host, args.port, args.log_level)
    return 0
