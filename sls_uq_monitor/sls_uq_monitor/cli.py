"""`sls-uq`: the project's command line (also `python -m sls_uq_monitor`).

Each sub-command lives in its own module, which provides ``configure_parser(parser)`` and
``main(args) -> int``; modules are imported only when their command runs, so `sls-uq --help` and
the pure-analysis commands stay fast and work without a ROS environment.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help)
COMMANDS = {
    "run": ("sls_uq_monitor.runner", "run the whole graph as separate processes and record it to a bag"),
    "propagate": ("sls_uq_monitor.propagate_cli", "propagate measurement uncertainty through the loop (no ROS)"),
    "model": ("sls_uq_monitor.model_cli", "export the reduced-order control model"),
    "calibration": ("sls_uq_monitor.calibration", "propagate calibration-parameter uncertainty (FLIR equation)"),
    "bench": ("sls_uq_monitor.bench", "benchmark the core's methods against Monte Carlo (paper's Table 1)"),
    "bag": ("sls_uq_monitor.bag_cli", "inspect or repair a recorded bag (info, repair)"),
    "replay": ("sls_uq_monitor.replay", "play a recorded bag back into a live graph"),
    "compare": ("sls_uq_monitor.compare", "offline Monte Carlo comparison, figures and report for a bag"),
    "demo": ("sls_uq_monitor.demo", "run both paper scenarios, compare them and print a summary"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sls-uq",
        description="SLS laser-power control loop under measurement uncertainty: run the ROS 2 graph, "
                    "propagate uncertainty with the distribution core, record, replay and compare.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        try:
            importlib.import_module(module).configure_parser(p)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            p.set_defaults(_missing=True)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_missing", False):
        parser.error(f"command '{args.command}' is not available in this build")
    return int(importlib.import_module(args._module).main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
