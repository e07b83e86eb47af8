"""``surgipose`` command line: parse -> build config -> call the library -> write results.

Each subcommand lives beside the library code it drives and exposes ``register(subparsers)``;
the list below is the only place that knows them all.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from . import __version__
from .errors import SurgiposeError

# module path -> it defines register(subparsers) adding one or more subcommands
COMMAND_MODULES = [
    "surgipose.commands.info",
    "surgipose.commands.track",
    "surgipose.commands.batch",
    "surgipose.commands.evaluate",
    "surgipose.commands.segment",
    "surgipose.commands.export",
    "surgipose.commands.synth",
]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="surgipose",
        description="Monocular surgical video -> per-frame tool kinematics (T_camera_tooltip, wrist pitch, "
                    "jaws) by differentiable render-and-compare. Units: metres, radians, seconds; "
                    "camera frame OpenCV (x right, y down, z forward); quaternions x,y,z,w.",
    )
    p.add_argument("--version", action="version", version=f"surgipose {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for mod in COMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except SurgiposeError as e:
        msg = " ".join(str(e).split())  # always one line
        print(f"surgipose {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"surgipose {args.command}: interrupted (partial results kept where the command says so)", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
