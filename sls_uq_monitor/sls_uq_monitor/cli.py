"""`sls-uq`: the project's command line (also `python -m sls_uq_monitor`).

Each sub-command lives in its own module, which provides ``configure_parser(parser)`` and
``main(args) -> int``; modules are imported only when their command runs, so `sls-uq --help` and
the pure-analysis commands stay fast and work without a ROS environment.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# command -> (module, one-line help)
COMMANDS = {
    "run": ("sls_uq_monitor.runner", "run the whole graph as separate processes and record it to a bag"),
    "propagate": ("sls_uq_monitor.propagate_cli", "propagate measurement uncertainty through the loop (no ROS)"),
    "model": ("sls_uq_monitor.model_cli", "export the reduced-order control model"),
    "calibration": ("sls_uq_monitor.calibration", "propagate calibration-parameter uncertainty (FLIR equation)"),
    "mlx90640": ("sls_uq_monitor.mlx90640_cli", "MLX90640 conversion of EEPROM + raw frames with quantisation and "
                 "emissivity uncertainty"),
    "bench": ("sls_uq_monitor.bench", "benchmark the core's methods against Monte Carlo (paper's Table 1)"),
    "bag": ("sls_uq_monitor.bag_cli", "inspect or repair a recorded bag (info, repair)"),
    "replay": ("sls_uq_monitor.replay", "play a recorded bag back into a live graph"),
    "noise": ("sls_uq_monitor.noise_cli", "measurement noise of a recorded run (estimate: fit it from the innovations)"),
    "compare": ("sls_uq_monitor.compare", "offline Monte Carlo comparison, figures and report for a bag"),
    "sweep": ("sls_uq_monitor.sweep", "sweep gains x noise families x plant uncertainty x seeds on Dask (no ROS)"),
    "demo": ("sls_uq_monitor.demo", "run both paper scenarios, compare them and print a summary"),
    "tune": ("sls_uq_monitor.tune", "uncertainty-aware PID tuning on the loop's distributions (settling vs power band)"),
}


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser; ``parser.subcommands`` maps each command to its sub-parser."""
    parser = argparse.ArgumentParser(
        prog="sls-uq",
        description="SLS laser-power control loop under measurement uncertainty: run the ROS 2 graph, "
                    "propagate uncertainty with the distribution core, record, replay and compare.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    parser.subcommands = {}
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        parser.subcommands[name] = p
        p.set_defaults(_module=module)
        try:
            importlib.import_module(module).configure_parser(p)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            p.set_defaults(_missing=True)
    return parser


def _innermost(parser: argparse.ArgumentParser, args) -> argparse.ArgumentParser:
    """The deepest sub-parser ``args`` went through (e.g. `sls-uq bag info`'s)."""
    while True:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                chosen = getattr(args, action.dest, None) if action.dest != argparse.SUPPRESS else None
                if chosen in action.choices:
                    parser = action.choices[chosen]
                    break
        else:
            return parser


def main(argv=None) -> int:
    parser = build_parser()
    # argparse hands a sub-command's unknown options back to the top-level parser, whose error
    # shows the top-level usage; report them with the sub-command's own usage instead (exit 2)
    args, extras = parser.parse_known_args(argv)
    sub = _innermost(parser.subcommands[args.command], args)
    if extras:
        sub.error(f"unrecognized arguments: {' '.join(extras)}")
    if getattr(args, "_missing", False):
        sub.error(f"command '{args.command}' is not available in this build")
    try:
        return int(importlib.import_module(args._module).main(args) or 0)
    except BrokenPipeError:
        # the reader went away (`sls-uq bag info B | head`): no traceback, as the Python docs advise
        # (signal docs, "Note on SIGPIPE"): stdout to devnull so the interpreter's flush at exit is quiet
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
