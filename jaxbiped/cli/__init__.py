"""The ``jaxbiped`` command line: ``build_parser``, ``main`` (the dispatch) and ``entry`` (the console command,
``jaxbiped = "jaxbiped.cli:entry"``, and ``python -m jaxbiped``).

Modules: ``args`` (the parser class with one-line errors, option types), ``parsers`` (every command's options),
``process`` (the process-wide JAX settings: XLA flags, CPU devices, compilation cache, float64, jax.distributed;
the CLI is the only place that sets them), ``inputs`` (the parameter file, the spec file's kind),
``mapworker`` (a sweep's maps drawn beside it), and one handler module per command (``simulate``, ``sweep``,
``plot``, ``compare``, ``summary``, ``boundary``, ``mfpt``, ``transfer``, ``reproduce``, ``bench``, ``tune``),
each with ``run(args)``: it calls the study to compute and save, then the plots to draw from the results.

Start-up stays lazy: the parser is built from ``parsers`` alone (argparse), so ``jaxbiped --help``, a
command's ``--help`` and a bad option import neither JAX nor matplotlib; only the chosen command's handler
module is imported (``importlib``, here), after ``process.set_up`` has set XLA_FLAGS. The commands that only
read saved results (``JAX_FREE``) skip ``process`` and do not import JAX at all.
"""
from __future__ import annotations

import atexit
import importlib
import os
import sys
import threading

from jaxbiped.cli.args import Parser
from jaxbiped.cli.parsers import COMMANDS
from jaxbiped.errors import SpecError, UsageError

DESCRIPTION = "The ``jaxbiped`` command line. Errors in input are reported in one line with exit status 2."
JAX_FREE = frozenset({"plot", "compare", "summary"})  # commands that read saved results only


def build_parser():
    """The ``jaxbiped`` argument parser: one sub-command per job (``parsers.COMMANDS``)."""
    p = Parser(prog="jaxbiped", description=DESCRIPTION)
    sub = p.add_subparsers(dest="command", required=True)
    for _, add in COMMANDS:
        add(sub)
    return p


def main(argv=None):
    """The ``jaxbiped`` command: parse argv (default sys.argv[1:]), set the process-wide options before JAX
    starts (``process.set_up``; not for ``JAX_FREE`` commands), then run the command's handler,
    ``jaxbiped.cli.<command>.run(args)``. Returns the exit status: 0, 2 after bad input (a one-line error on
    stderr), 130 after Ctrl-C; argparse's own errors exit with status 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command not in JAX_FREE:
            importlib.import_module(f"{__name__}.process").set_up(args.command)
        importlib.import_module(f"{__name__}.{args.command}").run(args)
    except (UsageError, SpecError) as e:
        print(f"jaxbiped {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # on a line of its own: a progress line (ended by "\r", not "\n") may be open
        print("\ninterrupted", file=sys.stderr)
        return 130
    return 0


def entry():
    """The ``jaxbiped`` console command and ``python -m jaxbiped``: ``main()``, then the exit handlers, then a
    quick exit. Python's own exit would then free every module and the XLA client one object at a time, ~1 s
    after a sweep (measured: 1.08 -> 0.05 s) with nothing left to write. Where a non-daemon thread is still
    running it exits the usual way instead."""
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        sys.exit(rc)
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)
