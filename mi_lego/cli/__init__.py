"""The ``mi-lego`` command: one parser, one subcommand module per area.

Each module in :data:`COMMAND_MODULES` has ``register(subparsers)``, which adds its
subcommands with ``set_defaults(func=...)``. The functions parse nothing themselves and
call the library; errors the user can fix (:class:`mi_lego.errors.MiLegoError`) are printed
as one line (exit 2).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import MiLegoError

COMMAND_MODULES = ("data", "face", "meshes", "demo", "evaluate", "pretrain", "encode", "render", "lego", "batch", "export", "reconstruct")


class CLIError(MiLegoError):
    """An error to print as one line, without a traceback."""


def parse_set(items: list[str] | None) -> dict:
    """``--set KEY=VALUE`` overrides -> ``{key: value}``; values are TOML literals, else strings."""
    import tomllib

    out: dict = {}
    for item in items or []:
        key, sep, val = item.partition("=")
        if not sep or not key.strip():
            raise CLIError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = tomllib.loads(f"v = {val}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = val  # a bare string
    return out


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    p = argparse.ArgumentParser(prog="mi-lego", description="LeGO stylized 3D faces on Mitsuba 3 / Dr.Jit.")
    p.add_argument("--version", action="version", version=f"mi-lego {__version__}")
    sub = p.add_subparsers(dest="command", metavar="<command>")
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    _show_defaults(p)
    return p


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Append ``(default: X)`` to the help of every flag with a default whose help does not name it."""
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sp in a.choices.values():
                _show_defaults(sp)
        elif (a.option_strings and a.help != argparse.SUPPRESS and a.default not in (None, False, [], argparse.SUPPRESS)
              and "default" not in (a.help or "")):
            a.help = f"{a.help} (default: %(default)s)" if a.help else "default: %(default)s"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if args.command is None else 2
    try:
        rc = args.func(args)
    except MiLegoError as e:  # every error the user can fix (mi_lego.errors)
        print(f"mi-lego {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mi-lego {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
