"""The ``sonoservo`` command line. Each subcommand lives in ``sonoservo.cli.<name>``
and exposes ``register(subparsers)``; this module only gathers them.

Units on the command line: mm and degrees (the API is SI). One vocabulary (``_common``): sizes
``WxH`` / ``NXxNYxNZ``, value lists ``a,b,…`` (also after their option when they start with a
minus sign: ``--initial-error -10,12,-14,10,20,-14``), ``--smoothing`` a coarse-to-fine list,
one set of ``--odometry`` names.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import pkgutil
import re
import signal
import sys
import threading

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


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where SIGINT raises KeyboardInterrupt: the run ends the same way."""


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) in the main thread for the block."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminated(signum, frame):
        raise Terminated

    old = signal.signal(signal.SIGTERM, terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _environment_message(exc: BaseException) -> str:
    """One line for an environment fault: the file and the system's reason, or the memory advice."""
    if isinstance(exc, MemoryError):
        return ("out of memory: reduce the sizes (--image-size, --roi-size, --block-size, the volume) or "
                "free memory")
    where = exc.filename if getattr(exc, "filename", None) is not None else None
    why = exc.strerror or str(exc) or type(exc).__name__
    if isinstance(exc, PermissionError):
        return f"permission denied: {where}" if where else f"permission denied ({why})"
    return f"{why}: {where}" if where else f"{type(exc).__name__}: {why}"


def _one_line(text) -> str:
    return " ".join(str(text).split())


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (docs/OUTCOMES.md): 0 done, 1 a safe stop,
    2 bad input, 3 an environment fault or an internal error, 130 interrupted (SIGINT/SIGTERM).
    No traceback reaches the user unless SONOSERVO_DEBUG=1 (then unexpected errors re-raise)."""
    from sonoservo.servo.stops import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_USAGE

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    debug = os.environ.get("SONOSERVO_DEBUG", "").strip() not in ("", "0")
    name = f"sonoservo {args.command}"
    try:
        with _sigterm_as_interrupt():
            rc = args.func(args)
    except (CLIError, ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError) as exc:
        if debug:
            raise
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        how = "SIGTERM" if isinstance(exc, Terminated) else (str(exc) or "SIGINT")
        print(f"{name}: interrupted ({how})", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (OSError, MemoryError) as exc:
        if debug:
            raise
        print(f"{name}: error: {_one_line(_environment_message(exc))}", file=sys.stderr)
        return EXIT_FAILURE
    except Exception as exc:
        if debug:
            raise
        print(f"{name}: error: {_one_line(f'{type(exc).__name__}: {exc}')} (an internal error; "
              f"SONOSERVO_DEBUG=1 shows the traceback)", file=sys.stderr)
        return EXIT_FAILURE
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
