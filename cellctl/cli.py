"""cellctl command line: one sub-command per module in cellctl/commands (imported lazily)."""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

# sub-command -> module in cellctl.commands; each module has add_arguments(parser) and run(args) -> int
COMMANDS = {
    "run": ("run", "run the cell daemon"),
    "sim": ("sim", "run simulated devices (the whole cell, or one: ur, camera, hans, modbus-robot, robotiq)"),
    "submit": ("submit", "submit a task JSON over zenoh and wait for its result"),
    "status": ("status", "print the cell status published on zenoh"),
    "check-config": ("check_config", "validate a config file"),
    "dump-config": ("dump_config", "print the embedded default config"),
    "detect-boxes": ("detect_boxes", "detect boxes of a known size in a depth image or cloud"),
    "locate": ("locate", "locate a CAD model / template in a scene cloud"),
    "merge-views": ("merge_views", "register several views into one model"),
    "recognize": ("recognize", "recognize instances of a model in a cluttered scene"),
    "segment": ("segment", "segment a scene into clusters"),
    "measure": ("measure", "minimal-volume oriented bounding box of a cloud"),
    "mesh": ("mesh", "surface reconstruction and CAD export"),
    "capture": ("capture", "capture frames from a configured camera"),
    "calibrate": ("calibrate", "hand-eye calibration: plan, collect, handeye, verify"),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cellctl", description="robot cell controller")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging on stderr")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (mod, help_) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.set_defaults(_module=mod)
        try:
            m = importlib.import_module(f"cellctl.commands.{mod}")
        except ModuleNotFoundError as e:
            if e.name == f"cellctl.commands.{mod}":
                sp.set_defaults(_missing=True)
                continue
            raise
        m.add_arguments(sp)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.command:
        parser.print_help(sys.stderr)
        return 2
    if getattr(args, "_missing", False):
        print(f"cellctl {args.command}: not available in this build", file=sys.stderr)
        return 2
    m = importlib.import_module(f"cellctl.commands.{args._module}")
    try:
        return int(m.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
