"""`surfpatch keys`: CurveZMQ key pairs for the daemons."""

import json


def register(commands):
    keys = commands.add_parser(
        "keys", help="CurveZMQ key files for the daemons",
        description="Make a CurveZMQ key pair: DIR/NAME.key (public: give it to the other side; a receiver's "
                    "goes into the encoder's --curve-clients folder) and DIR/NAME.key_secret (mode 0600; the "
                    "daemon refuses it if group or others can read it). Hand the secret to a unit with "
                    "LoadCredential= and pass --curve-secret credential:NAME.key_secret.")
    actions = keys.add_subparsers(dest="action", required=True, metavar="ACTION")
    generate = actions.add_parser("generate", help="write a new key pair", description=keys.description)
    generate.add_argument("folder", metavar="DIR", help="folder for the two files (made if missing)")
    generate.add_argument("--name", required=True, help="the key's name: the files' stem, e.g. encoder or rx1")
    generate.set_defaults(func=cmd_keys)


def cmd_keys(args):
    from surfpatch.daemon.security import generate_keys
    public, secret = generate_keys(args.folder, args.name)
    print(json.dumps({"public": str(public), "secret": str(secret)}))
    return 0
