"""The ``modiff`` command. Each subcommand lives in its own module, imported only when chosen,
so ``modiff serve`` never imports torch."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# subcommand -> (module, one-line help). Each module exposes add_arguments(parser) and run(args).
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "prepare": ("model.data.prepare", "convert BVH / DeepMimic / MoGlow files into a 20 fps clip file"),
    "train": ("model.nn.train", "train MoDiff (or the LSTM variant) on a prepared clip file"),
    "export": ("model.nn.export", "export a training run to an ONNX bundle"),
    "quantize": ("model.runtime.quantize", "write the int8 variant of a bundle (faster, same interface)"),
    "eval": ("model.eval.cli", "footstep, bone-length and reconstruction evaluation with report"),
    "eval-rollout": ("model.eval.long_rollout", "footstep rate of a long rollout per test clip against the recorded one"),
    "eval-styles": ("model.eval.styles.cli", "style accuracy, speed, cadence and rollouts of a styled bundle per style"),
    "generate": ("model.runtime.cli", "generate motion from a bundle, without the service"),
    "reconstruct": ("model.runtime.cli", "fill missing joints and frames with a bundle"),
    "serve": ("service.cli", "run the HTTP and gRPC service"),
}

# the extra that provides what a command imports beyond the serving install
TRAIN_ONLY = {"torch", "onnx", "onnxscript"}
EXTRA = {"train": "train", "export": "train", "eval": "eval"}
OUR_PACKAGES = {"model", "service", "modiff"}


def _usage() -> str:
    lines = ["usage: modiff COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<12} {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    lines += ["", "modiff COMMAND --help shows a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name = argv[0]
    if name not in SUBCOMMANDS:
        print(f"modiff: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(SUBCOMMANDS[name][0])
    except ModuleNotFoundError as e:
        return _missing_extra(name, e)
    parser = argparse.ArgumentParser(prog=f"modiff {name}", description=SUBCOMMANDS[name][1])
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    if getattr(module, "COMMAND_TAKES_NAME", False):
        module.add_arguments(parser, name)
    else:
        module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    args.command = name
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(module.run(args) or 0)
    except ModuleNotFoundError as e:  # a lazy import (``modiff eval --run`` needs torch)
        return _missing_extra(name, e)


def _missing_extra(command: str, error: ModuleNotFoundError) -> int:
    """Say which extra to install when a command needs a package the install lacks (exit 2)."""
    missing = (error.name or "").split(".")[0]
    if not missing or missing in OUR_PACKAGES:
        raise error
    extra = "train" if missing in TRAIN_ONLY else EXTRA.get(command, "train")
    print(f"modiff {command}: needs the Python package {missing!r}, which this install does not have; "
          f"install the {extra} extra: pip install 'modiff[{extra}]'", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
