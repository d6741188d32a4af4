"""The ``sonoservo`` command line. Each subcommand lives in ``sonoservo.cli.<name>``
and exposes ``register(subparsers)``; this module only gathers them.

Units on the command line: mm and degrees (the API is SI).
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from sonoservo import __version__


class CLIError(Exception):
    """A bad option or input: printed as 'sonoservo <cmd>: error: …', exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sonoservo",
        description="Intensity-based ultrasound visual servoing: simulator, servo tasks, studies.",
    )
    parser.add_argument("--version", action="version", version=f"sonoservo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{__name__}.{info.name}")
        if hasattr(mod, "register"):
            mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        rc = args.func(args)
    except (CLIError, ValueError, FileNotFoundError) as exc:
        print(f"sonoservo {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sonoservo {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
