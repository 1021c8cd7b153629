"""`surfpatch encoder` and `surfpatch receiver`: the daemons, their settings and checks."""

import json
import sys


def register(commands):
    from surfpatch.daemon.config import ENCODER_SETTINGS, RECEIVER_SETTINGS, add_arguments
    for name, table, help_text, description in (
            ("encoder", ENCODER_SETTINGS, "the streaming encoder daemon (frames in, records out)",
             "Subscribe (or PULL) to depth frames from scanners, encode each with the chosen transform and Q "
             "in a pool of workers (threads of this process, or processes with --worker-kind), and publish the records in sequence order. Settings: defaults < "
             "--config TOML < SURFPATCH_* environment < these options. SIGTERM/SIGINT drain and stop; SIGHUP "
             "reloads the codec settings. Events (ready, summary) go to stdout as JSON lines, logs to stderr."),
            ("receiver", RECEIVER_SETTINGS, "the receiver daemon (records in, reconstructed surfaces out)",
             "Subscribe to encoders, decode every record, densify, and write frames.jsonl, per-frame files "
             "and/or publish the reconstructed grids. Settings layer as for the encoder; SIGHUP reloads "
             "--densify and --method.")):
        sub = commands.add_parser(name, help=help_text, description=description)
        add_arguments(sub, table)
        sub.add_argument("--print-config", action="store_true", help="print the resolved settings as TOML and exit")
        sub.add_argument("--check-config", action="store_true", help="validate the settings and exit")
        sub.set_defaults(func=cmd_daemon, table=table, daemon=name)
    warm = commands.add_parser(
        "warm-up", help="compile every kernel into numba's cache, so the daemons start fast",
        description="Load, or the first time compile, every numba kernel surfpatch has (the compact codec's, the "
                    "densifier's and the undistortion's) into numba's cache: NUMBA_CACHE_DIR when set (the systemd "
                    "units set it to their CacheDirectory and run this as ExecStartPre), else __pycache__ beside "
                    "the installed modules. With an empty cache it takes about 30 s on two cores; afterwards a "
                    "daemon is READY in about a second. Run it once after installing or upgrading.")
    warm.set_defaults(func=cmd_warm_up)


def _emit(event):
    print(json.dumps(event), flush=True)


def cmd_daemon(args):
    from surfpatch.daemon.config import cli_values, format_config, resolve
    cli = cli_values(args, args.table)
    settings = resolve(args.table, cli)
    if args.print_config:
        print(format_config(args.table, settings), end="")
        return 0
    if args.daemon == "encoder":
        from surfpatch.daemon.encoder import Encoder as Daemon
        from surfpatch.daemon.encoder import check_settings
    else:
        from surfpatch.daemon.receiver import Receiver as Daemon
        from surfpatch.daemon.receiver import check_settings
    if args.check_config:
        described = check_settings(settings)     # what the daemon checks before it opens anything
        print(f"{args.daemon} configuration is valid" + (f": {described}" if described else ""), file=sys.stderr)
        return 0
    return Daemon(settings, reload_settings=lambda: resolve(args.table, cli), emit=_emit).run()


def cmd_warm_up(args):
    import os
    import time

    from surfpatch.codec import warm_up
    started = time.monotonic()
    warm_up()
    cache = os.environ.get("NUMBA_CACHE_DIR") or "__pycache__ beside the installed modules"
    print(f"warm-up: every kernel compiled or loaded in {time.monotonic() - started:.1f} s (cache: {cache})",
          file=sys.stderr)
    return 0
