"""`sls-uq model`: export the reduced-order control model of a scenario."""
from __future__ import annotations

import argparse
import json


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="paper-gaussian",
                   help="scenario name or YAML path (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print the model as JSON")


def main(args) -> int:
    from .scenario import load_scenario
    try:
        scenario = load_scenario(args.config)
    except (ValueError, FileNotFoundError) as exc:
        print(f"sls-uq model: {exc}")
        return 1
    model = scenario.control_model().as_dict()
    model["scenario"] = scenario.name
    model["controller"] = {"kp": scenario.pid.kp, "ki": scenario.pid.ki, "kd": scenario.pid.kd,
                           "setpoint": scenario.pid.setpoint, "p_min": scenario.pid.p_min,
                           "p_max": scenario.pid.p_max, "dt": scenario.pid.dt}
    if args.json:
        print(json.dumps(model, indent=2))
    else:
        print(f"Control model of scenario {scenario.name} ({model['description']})")
        print(f"  A = {model['A']}, B = {model['B']}, C = {model['C']}, D = {model['D']}, "
              f"y_offset = {model['y_offset']} degC")
        print(f"  x0 = {model['x0']}, dt = {model['dt']} s, static gain {model['static_gain_degC_per_W']:.4f} degC/W, "
              f"time constant {model['time_constant_s']:.3f} s")
        print(f"  input: {model['input'][0]}; output: {model['output'][0]}")
    return 0
