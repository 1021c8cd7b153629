"""The subcommands of ``surfpatch``, one module each.  Each has ``register(commands)``,
which adds its parser (and the function that runs it) to the argparse subparsers;
shared argument types and helpers are in :mod:`.common`."""
