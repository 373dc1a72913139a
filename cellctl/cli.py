"""cellctl command line: one sub-command per module in cellctl/commands (imported lazily)."""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import re
import sys
import traceback

# exit codes (README "Commands"): 0 done, 2 bad input or config, 3 no credible result;
# 1 only for an internal error (a defect), reported in one line on stderr
INTERNAL_ERROR = 1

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


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; with ``only`` (a command name) every command is listed but only that
    command's module is imported and its arguments added (``main`` parses one command, and the
    other modules' imports, e.g. the config schema, cost start-up time)."""
    p = argparse.ArgumentParser(prog="cellctl", description="robot cell controller")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging on stderr")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (mod, help_) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.set_defaults(_module=mod)
        if only is not None and name != only:
            continue
        try:
            m = importlib.import_module(f"cellctl.commands.{mod}")
        except ModuleNotFoundError as e:
            if e.name == f"cellctl.commands.{mod}":
                sp.set_defaults(_missing=True)
                continue
            raise
        m.add_arguments(sp)
    return p


# a comma-separated number list that starts with a minus sign ("-0.2,-0.5,0.7"): argparse would
# take it for an option, so it is attached to the option before it ("--viewpoint=-0.2,-0.5,0.7")
_NEGATIVE_LIST = re.compile(r"^-\.?[0-9][^,]*(,[^,]*)+$")


def _command_of(argv: list[str]) -> str | None:
    """The command ``argv`` names (its first word after the global ``-v`` options), or None
    (help, no command, an unknown word or option: the whole parser then reports it)."""
    for a in argv:
        if re.fullmatch(r"-v+|--verbose", a):
            continue
        return a if a in COMMANDS else None
    return None


def _defer_open3d_plotly() -> None:
    """Open3D's package import loads its plotly viewer (``open3d.visualization.draw_plotly``,
    which imports plotly and dash: about 0.4-0.6 s of a command's start) although no command
    draws. Before Open3D is imported, a stand-in module takes its place whose three functions
    import the real module when first called, so the viewer still works."""
    name = "open3d.visualization.draw_plotly"
    if "open3d" in sys.modules or name in sys.modules:
        return
    import types

    stub = types.ModuleType(name)

    def real():
        if sys.modules.get(name) is not stub:
            return sys.modules[name]
        del sys.modules[name]
        vis = sys.modules.get("open3d.visualization")
        bound = getattr(vis, "draw_plotly", None)
        mod = importlib.import_module(name)
        if vis is not None and bound is not None:
            vis.draw_plotly = bound   # the import binds the module there; Open3D binds the function
        return mod

    def forward(fn):
        def call(*a, **k):
            return getattr(real(), fn)(*a, **k)
        call.__name__ = call.__qualname__ = fn
        return call

    for fn in ("get_plotly_fig", "draw_plotly", "draw_plotly_server"):
        setattr(stub, fn, forward(fn))

    def attr(a):
        if a.startswith("__"):
            raise AttributeError(a)
        return getattr(real(), a)

    stub.__getattr__ = attr
    sys.modules[name] = stub


def _attach_negative_lists(argv: list[str]) -> list[str]:
    out: list[str] = []
    for a in argv:
        if out and out[-1].startswith("--") and "=" not in out[-1] and _NEGATIVE_LIST.match(a):
            out[-1] = f"{out[-1]}={a}"
        else:
            out.append(a)
    return out


def main(argv: list[str] | None = None) -> int:
    from cellctl.procs import bind_to_parent
    bind_to_parent()
    argv = _attach_negative_lists(list(sys.argv[1:] if argv is None else argv))
    _defer_open3d_plotly()
    parser = build_parser(only=_command_of(argv))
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
    except BrokenPipeError:
        # the reader of stdout went away (e.g. `| head`): nothing more to say, and no traceback
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 1
    except Exception as e:  # a defect, not bad input: one line (the traceback with -v), exit 1
        if args.verbose:
            traceback.print_exc(file=sys.stderr)
        hint = "" if args.verbose else f" (`cellctl -v {args.command} ...` prints the traceback)"
        print(f"cellctl {args.command}: internal error: {type(e).__name__}: {_one_line(e)}{hint}", file=sys.stderr)
        return INTERNAL_ERROR


def _one_line(e: BaseException) -> str:
    """An exception's message on one line, without terminal colour codes (Open3D adds them)."""
    msg = re.sub(r"\x1b\[[0-9;]*m", "", str(e))
    return " ".join(msg.split())[:500]


if __name__ == "__main__":
    sys.exit(main())
