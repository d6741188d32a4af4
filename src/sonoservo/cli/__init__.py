"""The ``sonoservo`` command line. Each subcommand lives in ``sonoservo.cli.<name>``
and exposes ``register(subparsers)``; this module only gathers them.

Units on the command line: mm and degrees (the API is SI). One vocabulary (``_common``): sizes
``WxH`` / ``NXxNYxNZ``, value lists ``a,b,…`` (also after their option when they start with a
minus sign: ``--initial-error -10,12,-14,10,20,-14``), ``--smoothing`` a coarse-to-fine list,
one set of ``--odometry`` names.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import re
import sys

from sonoservo import __version__

# a value (list) that starts with a minus sign: -10,12,-14 / -0.5 / -.5 / -1e-3,2
_NEGATIVE_VALUES = re.compile(r"-\.?\d[\d.,eE+\- ]*")
_EXPECTED_ONE = re.compile(r"argument (--[\w-]+)(?:/\S+)?: expected one argument")


class Parser(argparse.ArgumentParser):
    """An ArgumentParser (its subcommands' too) that takes a value starting with '-' after its
    option: argparse alone reads ``--initial-error -10,12,…`` as two options and fails with
    "expected one argument"; here the value is attached (``--initial-error=-10,12,…``) first."""

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else list(args)
        return super().parse_known_args(self.attach_negative_values(args), namespace)

    def _value_option(self, token: str):
        """The action of ``token`` when it names (or abbreviates) an option taking one value."""
        if not token.startswith("--") or "=" in token:
            return None
        acts = self._option_string_actions
        act = acts.get(token)
        if act is None and self.allow_abbrev:
            hits = {a for s, a in acts.items() if s.startswith(token)}
            act = hits.pop() if len(hits) == 1 else None
        if act is None or act.nargs is not None or not act.option_strings:
            return None
        return act

    def attach_negative_values(self, args: list[str]) -> list[str]:
        out, i = [], 0
        while i < len(args):
            a = args[i]
            if a == "--":
                out.extend(args[i:])
                break
            nxt = args[i + 1] if i + 1 < len(args) else None
            if (nxt is not None and self._value_option(a) is not None and _NEGATIVE_VALUES.fullmatch(nxt)
                    and nxt not in self._option_string_actions):
                out.append(f"{a}={nxt}")
                i += 2
                continue
            out.append(a)
            i += 1
        return out

    def error(self, message):
        m = _EXPECTED_ONE.match(message)
        act = self._option_string_actions.get(m.group(1)) if m else None
        if act is not None and (act.type in (int, float) or "," in str(act.metavar or act.default or "")):
            example = "-1" if act.type in (int, float) else "-10,..."
            message += f" (a value that starts with '-' can be attached with '=': {m.group(1)}={example})"
        super().error(message)


class CLIError(Exception):
    """A bad option or input: printed as 'sonoservo <cmd>: error: …', exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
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
