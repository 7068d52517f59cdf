"""``coolserve config check|show``: validate a config and print the effective values."""

from __future__ import annotations

import argparse

from daemon.config import load_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="validate and show the effective configuration")
    p.add_argument("action", choices=["check", "show"])
    p.add_argument(
        "--json",
        action="store_true",
        help='print JSON: the effective config (show), {"ok": true, "config": FILE} (check)',
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from daemon.cli import print_json

    cfg = load_config(args.config)
    if args.action == "check":
        from daemon.profile import profile_for_config

        profile_for_config(cfg)  # the profile it names, and its degrees against tp.modes
        if args.json:
            print_json({"ok": True, "config": args.config})
        else:
            print("config ok")
        return 0
    if args.json:
        print_json(cfg.model_dump(mode="json"))
    else:
        import yaml

        print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    return 0
