"""cellctl check-config FILE: exit 0 when valid, 2 with one message per problem."""
import sys

from cellctl.config import ConfigError, load_config


def add_arguments(p):
    p.add_argument("file", help="config YAML")


def run(args) -> int:
    try:
        cfg = load_config(args.file)
        from cellctl.preflight import preflight
        preflight(cfg, args.file)
    except ConfigError as e:
        for m in e.messages:
            print(m, file=sys.stderr)
        return 2
    print(f"{args.file}: ok", file=sys.stderr)
    return 0
