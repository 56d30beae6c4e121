"""The ``dlojax`` command: label recordings, simulate them, evaluate estimates, run a demo.

Every command reports bad input as one line on stderr and exits non-zero; set the
environment variable ``DLOJAX_DEBUG=1`` to see the traceback of an unexpected error.

Compiled code is kept between runs in JAX's persistent compilation cache, so that a
command run again on recordings of the same shape skips most of its compiling (see
:func:`compile_cache_dir` for where, and how to turn it off).
"""

from __future__ import annotations

import argparse
import os
import sys

from dlojax.cli import demo, evaluate, fit, label, plot, simulate
from dlojax.cli.common import (CHUNK, DEFAULT_TANGENT, EXIT_CHECK, PROG, TANGENTS, CLIError,
                               Parser, one_line)
from dlojax.compile_cache import CACHE_ENV, compile_cache_dir, use_compile_cache

__all__ = ["main", "build_parser", "CLIError", "compile_cache_dir", "CHUNK", "DEFAULT_TANGENT",
           "EXIT_CHECK", "TANGENTS"]


def build_parser() -> argparse.ArgumentParser:
    kw = dict(formatter_class=argparse.RawDescriptionHelpFormatter)
    p = Parser(
        prog=PROG,
        description="Shape of a cable from unordered optical-tracker markers (PCLG).",
        epilog=f"example:\n  {PROG} demo\n  {PROG} label --help\n\n"
        "Compiled code is kept between runs in $XDG_CACHE_HOME/dlojax/jit (~/.cache/dlojax/jit);\n"
        f"{CACHE_ENV}=DIR puts it elsewhere, {CACHE_ENV}=off turns it off.",
        **kw,
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for command in (label, simulate, evaluate, fit, plot, demo):
        command.add_parser(sub, **kw)
    return p


def main(argv=None) -> int:
    """Runs the command line; returns the exit status (0 on success). Uses a compilation
    cache of its own where JAX has none (:func:`compile_cache_dir`)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command not in ("plot", "animate"):  # drawing compiles nothing
            use_compile_cache()
            from dlojax.sharding import start_processes, use_cpu_cores  # (imports JAX)

            use_cpu_cores()  # one CPU device a core, the batches sharded over them
            if hasattr(args, "coordinator"):  # a job of several processes, where asked
                start_processes(args.coordinator, args.num_processes, args.process_id)
        return args.func(args)
    except (CLIError, ValueError, OSError) as e:
        if os.environ.get("DLOJAX_DEBUG"):
            raise
        print(f"{PROG} {args.command}: error: {one_line(e)}", file=sys.stderr)
        for line in getattr(e, "details", ()):  # e.g. a bag's topics, one a line
            print(f"  {line}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if os.environ.get("DLOJAX_DEBUG"):
            raise
        print(
            f"{PROG} {args.command}: error: unexpected {type(e).__name__}: {one_line(e)} "
            f"(set DLOJAX_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return 1

