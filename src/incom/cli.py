"""One entry point, ``incom <command>``; each command lives in its own module, imported only when used."""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help); a module defines add_arguments(parser) and main(args) -> int | None.
COMMANDS = {
    "quickstart": ("incom.quickstart", "collect demos, train the tiny preset, evaluate, plot (embedded default)"),
    "collect": ("incom.envs.collect", "collect scripted-expert demos on the embedded Fetch suite"),
    "train": ("incom.train", "train a policy on demo folders"),
    "eval": ("incom.evaluate", "evaluate a trained policy with the paper's protocol"),
    "serve": ("incom.serve.server", "serve a trained policy over WebSocket + msgpack"),
    "bench": ("incom.bench", "benchmarks (latency, ...)"),
    "plot": ("incom.viz", "plots: scale-weights, attention, success, learning-curve"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="incom", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        try:
            importlib.import_module(module).add_arguments(p)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
            p.set_defaults(_missing=module)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "_missing", None):
        print(f"incom {args.command}: not available in this install ({args._missing} missing)", file=sys.stderr)
        return 2
    return importlib.import_module(args._module).main(args) or 0


if __name__ == "__main__":
    sys.exit(main())
