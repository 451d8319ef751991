"""The ``surfemb`` command line: one entry point, one module per subcommand.

Each subcommand lives in its own module that defines ``add_arguments(parser)`` and
``run(args) -> int``. Modules are imported only when their subcommand is chosen, so
``surfemb --help`` is instant and no subcommand pays for another's imports (torch, GL, ROS).
Subcommands that need ROS (later: bag tools) will live in ``surfemb_ros`` and be named here by
module path only, so importing this module never imports ROS.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import traceback

#: subcommand -> (module path, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("surfemb_core.cli.synth", "render synthetic training scenes as a BOP dataset"),
    "train": ("surfemb_core.cli.train", "train query and key models on BOP-format folders"),
    "infer": ("surfemb_core.cli.infer", "estimate poses on a BOP split, write a BOP results CSV"),
    "eval": ("surfemb_core.cli.eval", "score a BOP results CSV (AR_VSD, AR_MSSD, AR_MSPD, ADD-S)"),
    "show": ("surfemb_core.cli.show", "draw embeddings and correspondence distributions"),
    "show-results": ("surfemb_core.cli.show_results", "draw estimated and true outlines"),
    "import-checkpoint": ("surfemb_core.cli.import_checkpoint",
                          "convert an authors' SurfEmb checkpoint to the project's format"),
    "demo": ("surfemb_core.cli.demo", "run the demo on the embedded default model"),
    "bag": ("surfemb_ros.bag.cli",
            "rosbag2 (MCAP) bags: from-bop, replay through the node, info"),
}


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="surfemb",
        description="SurfEmb 6D pose estimation: data, training, inference and evaluation.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="subcommands:\n" + "\n".join(f"  {k:<18} {h}" for k, (_, h) in COMMANDS.items()),
    )
    parser.add_argument("command", nargs="?", help="one of the subcommands below")
    return parser


def error_line(err: BaseException) -> str:
    """One line for a user: the project error's message, or an OSError's reason and path(s)
    (``Not a directory: out/file/sub``), without the ``[Errno N]`` prefix."""
    if isinstance(err, OSError) and not hasattr(err, "path") and err.strerror:
        paths = [str(p) for p in (err.filename, err.filename2) if p is not None]
        return f"{err.strerror}: {' -> '.join(paths)}" if paths else err.strerror
    return " ".join(str(err).split()) or type(err).__name__


def main(argv: list[str] | None = None) -> int:
    """Run ``surfemb <command> [args]``; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        top.print_usage(sys.stderr)
        print(f"surfemb: unknown command '{name}' (choose from {', '.join(COMMANDS)})",
              file=sys.stderr)
        return 2
    module_path, help_text = COMMANDS[name]
    module = importlib.import_module(module_path)
    parser = argparse.ArgumentParser(prog=f"surfemb {name}", description=help_text)
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    from surfemb_core.errors import SurfEmbError

    try:
        return int(module.run(args) or 0)
    except (SurfEmbError, OSError) as err:
        # bad input and I/O failures: one line naming the path (the traceback with DEBUG)
        level = logging.getLevelName(args.log_level.upper())
        if isinstance(level, int) and level <= logging.DEBUG:
            traceback.print_exc()
        print(f"surfemb {name}: error: {error_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"surfemb {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
