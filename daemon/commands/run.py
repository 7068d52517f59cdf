"""``coolserve run [--policy coolserve] [--dry-run]``: the live daemon.

Order: load the config (invalid -> one message, nothing starts), bind the API port, compose the
adapters (NVML, cooling unit and serving backend are probed; a failure closes what was opened
and exits 2), then serve the REST API (``api.host:api.port``) with uvicorn. The API's lifespan
starts the runtime in the background (daemon, simulated-rack stepper, proxy on
``proxy.host:proxy.port``) and stops it again; a failed start shuts the server down (exit 2).
SIGINT / SIGTERM / SIGHUP stop the server, so the lifespan runs ``Daemon.stop()``: clocks
reset, cooling to its safe setpoint, then every saved GPU and cooling-unit control restored. A
second signal forces the exit (the restore still runs). ``--dry-run`` runs everything on the
simulated rack in wall-clock time, with synthetic clients (``--load-rps``) instead of the proxy.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from collections.abc import Callable
from typing import Any

from daemon.config import load_config


def register(sub: argparse._SubParsersAction) -> None:
    from daemon.core.policy import NAMED

    p = sub.add_parser("run", help="run the live daemon (REST API, metrics, proxy)")
    live = sorted(n for n, pol in NAMED.items() if not pol.oracle)  # the oracle needs a trace
    p.add_argument("--policy", default="coolserve", choices=live)
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="simulated rack, GPUs, cooling and pools in wall-clock time (no hardware)",
    )
    p.add_argument("--host", default=None, help="API listen address (default: api.host)")
    p.add_argument("--port", type=int, default=None, help="API listen port (default: api.port)")
    p.add_argument("--no-proxy", action="store_true", help="do not start the proxy")
    p.add_argument(
        "--classifier",
        choices=["config", "length"],
        default="config",
        help="proxy classifier: config (classifier section, daemon.classify) or the length "
        "fallback (max_tokens, else proxy.expected_gen_tokens); a dry run's jobs get that "
        "classifier's confusion",
    )
    p.add_argument("--decision-log", metavar="FILE", default=None, help="JSON-lines log file")
    p.add_argument(
        "--load-rps", type=float, default=2.0, help="dry run: synthetic requests per second"
    )
    p.add_argument("--seed", type=int, default=0, help="dry run: synthetic load seed")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.add_argument("--json", action="store_true", help="print the stop summary as JSON")
    p.set_defaults(func=run)


# SIGHUP too: a closed terminal must not kill the daemon without the restore.
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _DropStartupTraceback(logging.Filter):
    """uvicorn logs a failed lifespan with a traceback; ours is printed as one line instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        from daemon.compose import StartupError

        exc = record.exc_info[1] if record.exc_info else None
        return not isinstance(exc, StartupError)


def run(args: argparse.Namespace) -> int:
    from daemon.cli import CommandError
    from daemon.compose import StartupError, compose
    from daemon.core.policy import policy_by_name
    from daemon.proxy.server import bind_socket

    cfg = load_config(args.config)
    try:
        policy = policy_by_name(args.policy)
    except ValueError as e:
        raise CommandError(str(e)) from None
    if args.load_rps < 0:
        raise CommandError("--load-rps must be >= 0")
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    host = args.host or cfg.api.host
    port = args.port if args.port is not None else cfg.api.port
    try:
        sock = bind_socket(host, port)
    except OSError as e:
        raise CommandError(f"api: cannot listen on {host}:{port}: {e.strerror}") from None
    try:
        try:
            comp = compose(cfg, dry_run=args.dry_run)
        except StartupError as e:
            raise CommandError(str(e)) from None
        try:
            summary = asyncio.run(_serve(args, comp, policy, sock))
        except StartupError as e:
            raise CommandError(str(e)) from None
    finally:
        with contextlib.suppress(OSError):
            sock.close()
    if args.json:
        from daemon.cli import print_json

        print_json(summary)
    errors = summary.get("errors") or []
    for e in errors:
        sys.stderr.write(f"coolserve: restore failed: {e}\n")
    return 1 if errors else 0


async def _serve(args: argparse.Namespace, comp: Any, policy: Any, sock: Any) -> dict[str, Any]:
    # Stop signals are ours from the first moment on the loop: a Ctrl-C while the runtime is
    # built used to raise KeyboardInterrupt inside uvicorn (a traceback). One that arrives
    # before the server exists stops it as soon as it does.
    loop = asyncio.get_running_loop()
    n_signals = 0
    server: Any = None
    runtime: Any = None

    def on_signal(signum: int) -> None:
        nonlocal n_signals
        n_signals += 1
        name = signal.Signals(signum).name
        sys.stderr.write(f"coolserve: {name}: stopping, restoring clocks and cooling\n")
        if server is not None:
            server.should_exit = True
            if n_signals > 1:  # also stop waiting for the proxy's requests in flight
                server.force_exit = True
                if runtime is not None:
                    runtime.hurry()

    def adopt(s: Any, rt: Any) -> None:
        nonlocal server, runtime
        server, runtime = s, rt

    for sig in _STOP_SIGNALS:
        loop.add_signal_handler(sig, on_signal, sig)
    try:
        return await _serve_until_stopped(args, comp, policy, sock, lambda: n_signals, adopt)
    finally:
        for sig in _STOP_SIGNALS:
            loop.remove_signal_handler(sig)


async def _serve_until_stopped(
    args: argparse.Namespace,
    comp: Any,
    policy: Any,
    sock: Any,
    signals: Callable[[], int],
    on_server: Callable[[Any, Any], None],
) -> dict[str, Any]:
    """Build the runtime and serve it until a stop signal (``signals()``: how many so far;
    ``on_server`` hands the uvicorn server and the runtime to the signal handler)."""
    import uvicorn

    from daemon.api import create_api
    from daemon.live import LiveRuntime, SyntheticLoad

    classifier = confusion = None
    if args.classifier == "length":
        import numpy as np

        from daemon.proxy.classifier import LengthClassifier

        classifier = LengthClassifier(comp.cfg.proxy.expected_gen_tokens, comp.cfg.classes)
        confusion = np.array(classifier.unbounded_confusion())  # the dry run's clients: no bound
    try:
        runtime = LiveRuntime(
            comp.cfg,
            policy,
            comp,
            dry_run=args.dry_run,
            load=SyntheticLoad(rate_per_s=args.load_rps, seed=args.seed),
            run_proxy=not args.no_proxy,
            decision_log_path=args.decision_log,
            classifier=classifier,
            confusion=confusion,
        )
    except BaseException:
        await comp.aclose()
        raise
    host, port = sock.getsockname()[:2]

    def started() -> None:
        where = f"; proxy on {runtime.proxy_url}" if runtime.proxy_url else ""
        names = ", ".join(f"{k} {v}" for k, v in runtime.names.items())
        sys.stderr.write(
            f"coolserve: running policy {policy.name} ({names}); "
            f"API on http://{host}:{port}{where}\n"
        )

    def start_failed(e: BaseException) -> None:
        server.should_exit = True  # the error is raised after the server has shut down

    app = create_api(
        runtime, background_start=True, on_started=started, on_start_failed=start_failed
    )
    logging.getLogger("uvicorn.error").addFilter(_DropStartupTraceback())
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            lifespan="on",
            log_level=args.log_level,
            access_log=False,
            timeout_graceful_shutdown=5,
        )
    )
    server.capture_signals = contextlib.nullcontext  # type: ignore[method-assign]
    on_server(server, runtime)
    if signals():  # a stop asked for while the runtime was built: start, then stop at once
        server.should_exit = True
    try:
        await server.serve(sockets=[sock])
    finally:
        summary = await runtime.stop()  # no-op when the lifespan already stopped it
    if runtime.start_error is not None and not isinstance(
        runtime.start_error, asyncio.CancelledError
    ):
        raise runtime.start_error
    if summary.get("errors"):  # each one follows as "restore failed: ..."
        sys.stderr.write("coolserve: stopped; not everything was restored\n")
    else:
        sys.stderr.write("coolserve: stopped; GPU clocks reset, cooling at its safe setpoint\n")
    return summary
