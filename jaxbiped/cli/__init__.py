"""The ``jaxbiped`` command line: ``main`` (the dispatch), ``build_parser`` and ``entry`` (the console
command, ``jaxbiped = "jaxbiped.cli:entry"``, and ``python -m jaxbiped``).

One module per command (``simulate``, ``sweep``, ``plot``, ``compare``, ``summary``, ``boundary``, ``mfpt``,
``transfer``, ``reproduce``, ``bench``, ``tune``), each with its parser, ``add(sub)``, next to its handler,
``run(args)``: the handler calls the study to compute and save, then the plots to draw from the results. Beside
them: ``args`` (the parser class with one-line errors, option types), ``process`` (the process-wide JAX
settings: XLA flags, CPU devices, compilation cache, float64, jax.distributed; the CLI is the only place that
sets them), ``inputs`` (the parameter file, the spec file's kind) and ``mapworker`` (a sweep's maps drawn
beside it).

Start-up stays lazy: ``COMMANDS`` names every command with its one-line help, so ``jaxbiped --help`` and a
mistyped command import nothing heavy. Only the chosen command's module is imported (``importlib``, here, the
CLI's one lazy step), after ``process.set_up`` has set XLA_FLAGS; its parser then reads the command's options.
The commands that only read saved results (``JAX_FREE``) skip ``process`` and do not import JAX at all.
"""
from __future__ import annotations

import atexit
import importlib
import os
import sys
import threading

from jaxbiped.cli.args import Parser
from jaxbiped.errors import SpecError, UsageError

DESCRIPTION = "The ``jaxbiped`` command line. Errors in input are reported in one line with exit status 2."
JAX_FREE = frozenset({"plot", "compare", "summary"})  # commands that read saved results only
# every command, in the order `jaxbiped --help` lists them, with its one-line help
COMMANDS = {
    'simulate': 'simulate one run and write plots',
    'sweep': 'run a sweep file (TOML) of closed-loop walks into a Zarr store, then plot maps',
    'plot': 'draw stability maps from saved sweep results',
    'compare': 'paired comparison of two values of one axis of a finished sweep',
    'summary': 'one row per value of an axis of a finished sweep: success, paired test, costs',
    'boundary': 'critical push (50 %% success) per phase and variant, by batched bisection',
    'mfpt': 'mean first-passage time: steps walked before a fall under random pushes',
    'transfer': "the same walking controller on the package's physics and on MuJoCo's",
    'reproduce': "the paper's simulation study (Figs. 4-8): metrics.json, report.md, figures",
    'bench': 'throughput of the closed-loop step (vmapped metrics.evaluate) vs MuJoCo',
    'tune': "tune the compensator's gains by gradient descent through the closed-loop walk",
}


def build_parser(command=None, module=None):
    """The ``jaxbiped`` argument parser: one sub-command per job (``COMMANDS``), the options of ``command``
    from its module's ``add(sub)`` (the others with their one-line help only)."""
    p = Parser(prog="jaxbiped", description=DESCRIPTION)
    sub = p.add_subparsers(dest="command", required=True)
    for name, help in COMMANDS.items():
        if name == command:
            module.add(sub)
        else:
            sub.add_parser(name, help=help)
    return p


def _command(argv):
    """The command argv names (its first word not an option), or None."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv=None):
    """The ``jaxbiped`` command: find the command in argv (default sys.argv[1:]), set the process-wide options
    before JAX starts (``process.set_up``; not for ``JAX_FREE`` commands), load the command's module, parse
    its options and run its handler, ``jaxbiped.cli.<command>.run(args)``. Returns the exit status: 0, 2 after
    bad input (a one-line error on stderr), 130 after Ctrl-C; argparse's own errors exit with status 2."""
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command(argv)
    if command not in COMMANDS:  # the overall help, or argparse's one-line error for a missing or unknown command
        build_parser().parse_args(argv)
        return 2
    try:
        if command not in JAX_FREE:
            importlib.import_module(f"{__name__}.process").set_up(command)
        module = importlib.import_module(f"{__name__}.{command}")
        args = build_parser(command, module).parse_args(argv)
        module.run(args)
    except (UsageError, SpecError) as e:
        print(f"jaxbiped {command}: error: {e}", file=sys.stderr)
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
