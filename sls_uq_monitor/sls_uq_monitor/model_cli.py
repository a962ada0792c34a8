"""`sls-uq model`: export the reduced-order control model of a scenario, or identify it anew from
the grid simulator (`sls-uq model identify`, needed after any change of the plant parameters)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", nargs="?", choices=("show", "identify"), default="show",
                   help="show: print the scenario's control model (default); identify: identify it from the "
                        "grid simulator for the scenario's plant parameters and store it")
    p.add_argument("--config", default="paper-gaussian",
                   help="scenario name or YAML path (default: %(default)s)")
    p.add_argument("--out", type=Path, default=None,
                   help="identify: directory to store the model in (default: the package's models "
                        "directory; add other directories to SLS_UQ_MODEL_PATH)")
    p.add_argument("--json", action="store_true", help="print the model as JSON")


def main(args) -> int:
    from sls_thermal_plant import model_identification as ident

    from .scenario import load_scenario
    try:
        scenario = load_scenario(args.config)
        if args.action == "identify":
            identified = ident.identify(scenario.plant)
            path = ident.save(identified, args.out or ident.MODEL_DIR)
            if not args.json:
                print(f"identified a first-order model from {ident.TICKS} grid-simulator periods: gain "
                      f"{identified.gain:.5f} degC/W, time constant {identified.time_constant:.4f} s; "
                      f"validation RMS by order {[round(v['validation_rms'], 6) for v in identified.orders.values()]} "
                      f"degC; stored in {path}")
        shown = scenario.control_model()
        model = shown.as_dict()
    except (ValueError, FileNotFoundError) as exc:
        print(f"sls-uq model: {exc}")
        return 1
    model["scenario"] = scenario.name
    model["controller"] = {"kp": scenario.pid.kp, "ki": scenario.pid.ki, "kd": scenario.pid.kd,
                           "setpoint": scenario.pid.setpoint, "p_min": scenario.pid.p_min,
                           "p_max": scenario.pid.p_max, "dt": scenario.pid.dt}
    if args.json:
        print(json.dumps(model, indent=2))
    elif args.action == "show":
        print(f"Control model of scenario {scenario.name} ({model['description']}), {model['origin']}")
        print(f"  A = {model['A']}, B = {model['B']}, C = {model['C']}, D = {model['D']}, "
              f"y_offset = {model['y_offset']} degC")
        print(f"  x0 = {model['x0']}, dt = {model['dt']} s, static gain {model['static_gain_degC_per_W']:.4f} degC/W, "
              f"time constant {model['time_constant_s']:.3f} s")
        print(f"  input: {model['input'][0]}; output: {model['output'][0]}")
    return 0
