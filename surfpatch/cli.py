"""The ``surfpatch`` command line: one module per subcommand in :mod:`surfpatch.commands`.

Every subcommand has ``--help``.  Bad input ends with one line on stderr naming the
input and the problem, and exit status 2; a bug ends with one line and status 1
(``SURFPATCH_DEBUG=1`` shows the traceback).  Building the parser imports no
numerics, so ``surfpatch --help`` and ``--version`` are instant.
"""

import argparse
import os
import sys

from surfpatch import __version__
from surfpatch.commands import bench, camera, daemons, decode, demo, encode, evaluate, keys, replay, report, simulate
from surfpatch.commands.common import UsageError

#: The subcommands, in the order ``--help`` lists them.
COMMANDS = (encode, decode, evaluate, simulate, daemons, keys, demo, replay, camera, report, bench)


def build_parser():
    parser = argparse.ArgumentParser(
        prog="surfpatch",
        description="Compress single-valued 3-D surface patches (depth frames, range scans, meshes) "
                    "with the DFT/DCT/DWT structured-plane codec, and reconstruct them.")
    parser.add_argument("--version", action="version", version=f"surfpatch {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands.required = True
    for command in COMMANDS:
        command.register(commands)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    from surfpatch.base import SurfpatchError
    try:
        return args.func(args)
    except (SurfpatchError, UsageError) as exc:
        print(f"surfpatch: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # `surfpatch decode r.spc -o - --format xyz | head`: the reader has all it wanted.
        # Quiet, as a shell tool is, with a shell's status for it (128 + SIGPIPE).
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:
        where = exc.filename if exc.filename else "I/O"
        print(f"surfpatch: error: {where}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("surfpatch: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: one line for the user, the traceback on request
        if os.environ.get("SURFPATCH_DEBUG"):
            raise
        print(f"surfpatch: internal error: {type(exc).__name__}: {exc} "
              "(run with SURFPATCH_DEBUG=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
