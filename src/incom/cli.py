"""One entry point, ``incom <command>``; each command lives in its own module, imported only when used.

A failing command prints one line, ``incom <command>: error: <problem>``, and exits 1 (``--debug`` or
``INCOM_DEBUG=1`` re-raise it with its traceback); argparse usage errors exit 2, Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# command -> (module, one-line help); a module defines add_arguments(parser) and main(args) -> int | None.
COMMANDS = {
    "quickstart": ("incom.quickstart",
                   "collect demos, train the tiny preset, evaluate, plot (embedded default)"),
    "collect": ("incom.envs.collect", "collect scripted-expert demos on the embedded Fetch suite"),
    "train": ("incom.train", "train a policy on demo folders"),
    "eval": ("incom.evaluate", "evaluate a trained policy with the paper's protocol"),
    "serve": ("incom.serve.server", "serve a trained policy over WebSocket + msgpack"),
    "bench": ("incom.bench", "benchmarks (latency, ...)"),
    "plot": ("incom.viz", "plots: scale-weights, attention, success, learning-curve"),
}
# What a user can cause (bad paths, values, ports, devices; socket's OverflowError is a port beyond 65535);
# any other exception is reported as a likely bug.
USER_ERRORS = (ValueError, OSError, RuntimeError, ImportError, OverflowError)
DEBUG_HELP = "on an error, show the Python traceback instead of one line (also INCOM_DEBUG=1)"


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``incom`` parser. Only ``command``'s module is imported, to add its options: the others are listed
    with their one-line help, so ``incom --help`` stays fast (no torch)."""
    parser = argparse.ArgumentParser(prog="incom", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            # SUPPRESS: a subparser default would overwrite a --debug given before the command
            p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP)
            importlib.import_module(module).add_arguments(p)
    return parser


def command_in(argv: list[str]) -> str | None:
    """The command word: the first non-option, since top-level options (-h, --debug) take no value."""
    return next((a for a in argv if not a.startswith("-")), None)


def check_device(device: str) -> None:
    """ValueError unless torch can use ``device``, so ``--device cuda`` fails before a model is loaded."""
    import torch  # only commands with --device get here, and they import torch anyway

    try:
        dev = torch.device(device)
    except RuntimeError as e:
        raise ValueError(f"--device {device}: not a torch device (try cpu, cuda or cuda:0)") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        why = "this torch build has no CUDA" if torch.version.cuda is None else "no CUDA GPU is visible"
        raise ValueError(f"--device {device}: {why}; use --device cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) visible")


def describe(e: BaseException) -> str:
    """One line naming the problem: OSErrors as 'path: reason', unexpected types with their name, a hint."""
    if isinstance(e, SystemExit):  # a command's own exit message
        text = str(e.code)
    elif isinstance(e, OSError) and e.filename is not None and e.strerror:
        files = f"{e.filename} -> {e.filename2}" if e.filename2 is not None else str(e.filename)
        text = f"{files}: {e.strerror}"
    elif isinstance(e, OSError) and e.strerror:  # str() would prefix "[Errno 98]"
        text = e.strerror
    else:
        text = str(e) or type(e).__name__
    if not isinstance(e, (*USER_ERRORS, SystemExit)):
        text = f"{type(e).__name__}: {text} (likely a bug; --debug shows the traceback)"
    return " ".join(text.split())


def _debug_env() -> bool:
    return os.environ.get("INCOM_DEBUG", "") not in ("", "0")


def _parse(argv: list[str]) -> tuple[argparse.Namespace, bool]:
    """(args, debug); usage errors and a command whose dependencies are missing exit 2, as in argparse."""
    command = command_in(argv)
    try:
        parser = build_parser(command)
    except ModuleNotFoundError as e:
        if "--debug" in argv or _debug_env():
            raise
        print(f"incom {command}: error: not available in this install ({e})", file=sys.stderr)
        raise SystemExit(2) from None
    args, extra = parser.parse_known_args(argv)  # known: a --debug after a plot/bench subcommand is left over
    if any(a != "--debug" for a in extra):
        parser.error(f"unrecognized arguments: {' '.join(a for a in extra if a != '--debug')}")
    # popped: --debug is the CLI's, not the command's (train saves its args and compares them on --resume)
    debug = vars(args).pop("debug") or "--debug" in extra or _debug_env()
    return args, debug


def _run(args: argparse.Namespace) -> int:
    if getattr(args, "device", None) is not None:
        check_device(args.device)
    return importlib.import_module(COMMANDS[args.command][0]).main(args) or 0


def main(argv: list[str] | None = None) -> int:
    args, debug = _parse(sys.argv[1:] if argv is None else list(argv))
    try:
        return _run(args)
    except KeyboardInterrupt:
        if debug:
            raise
        return 130
    except (SystemExit, Exception) as e:
        if debug or (isinstance(e, SystemExit) and not isinstance(e.code, str)):
            raise
        message = describe(e)
    # Printed after the handler: the freed traceback closes any open progress bar first, so this line is last.
    # Messages may name their command already (for callers outside the CLI): it is named once.
    message = message.removeprefix(f"incom {args.command}: ").removeprefix(f"{args.command}: ")
    print(f"incom {args.command}: error: {message}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
