"""`sls-uq run`: the whole graph as separate processes (each through `ros2 run`), recorded.

The runner writes the scenario (with the command line's overrides applied) to one parameter file
that every node reads, starts the nodes, follows the run through its own small rclpy node (it
records the ticks the plant published on /clock and the controller's answers on /sls/laser/power),
and when the run is complete stops every process with SIGINT, the recorder last so it sees every
message. Ctrl-C stops the run the same way.

The run is complete (whichever comes first; none of them can wait for ever):

* every one of the N ticks has its power command (the only way in lockstep, where the plant waits);
* the plant logged "run complete: N ticks" (its log file, polled by the runner); or
* real time: /clock of the last tick N-1 arrived more than one control period plus
  ``ANSWER_GRACE_S`` ago (the plant completes one period after publishing it, and does not wait
  for the answer).

After that the runner waits at most ``ANSWER_GRACE_S`` for answers still on their way.
*Unanswered ticks* = ticks the plant published (/clock seen) without a power command for them; in
real time the plant then applied the latest command it had. Exit status (``main``): 0 = complete,
unanswered ticks (real time) listed in the summary and in ``--json`` but not a failure; 2 = complete
but data is missing: a tick 0..N-1 with neither /clock nor power seen, or an unanswered tick in
lockstep (where the plant cannot advance without the answer, so the runner lost it); 1 = the run
failed (timeout, a node exited early, bad options).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from sls_graph import uq_wire
from sls_graph.topics import (
    CLOCK_TOPIC,
    FIELD_TOPIC,
    IMAGE_TOPIC,
    POWER_TOPIC,
    UQ_STATUS_TOPIC,
    format_topic_counts,
)
from sls_thermal_plant.measurement_noise import NOISE_NAMES, parse_noise_spec

DEFAULT_BAG_ROOT = Path(os.environ.get("SLS_UQ_ROOT", ".")) / "bags"
ANSWER_GRACE_S = 1.0      # wall seconds the runner waits for the last answers once the plant is done
MONITOR_MAX_LAG = 8        # lockstep: ticks the monitor may fall behind the plant (plant_node)
MONITOR_GRACE_S = 5.0     # ... and for the monitor's last statuses (its status_timeout is 2 s)
COMPLETE_LINE = "run complete:"   # the plant's log line (plant_node.ThermalPlantNode._advance)
EXIT_DATA_MISSING = 2
#: The command of each node before its ``--ros-args`` (tests may swap one for a stand-in)
NODE_COMMANDS = {
    "recorder": ["ros2", "run", "sls_uq_monitor", "recorder"],
    "uq_monitor": ["ros2", "run", "sls_uq_monitor", "uq_monitor"],
    "pid_controller": ["ros2", "run", "sls_pid_controller", "pid_controller"],
    "thermal_camera": ["ros2", "run", "sls_thermal_plant", "thermal_camera"],
    "thermal_plant": ["ros2", "run", "sls_thermal_plant", "thermal_plant"],
}


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="paper-gaussian",
                   help="scenario name (paper-gaussian, paper-uniform) or path of a scenario YAML "
                        "(default: %(default)s)")
    p.add_argument("--iterations", type=int, default=None,
                   help="control ticks to run (default: the scenario's, 200 for the paper scenarios)")
    p.add_argument("--seed", type=int, default=None, help="camera noise seed (default: the scenario's)")
    p.add_argument("--noise", default=None, metavar="SPEC",
                   help="override the camera's per-frame measurement noise, SPEC = name[:p1,p2,...] with the "
                        "parameters of the camera's noise_parameters (e.g. gaussian:0.75, uniform:1.5, "
                        "norm:0.5,0.5 = loc 0.5 scale 0.5, laplace:0,0.35; a bare name keeps its defaults); "
                        "names: " + ", ".join(NOISE_NAMES))
    p.add_argument("--monitor-noise", default=None, metavar="SPEC",
                   help="the per-frame noise the uq_monitor assumes (its noise_model / noise_model_parameters; "
                        "same SPEC form; default: the camera's)")
    p.add_argument("--control-rate", type=float, default=None, metavar="HZ",
                   help="control rate = camera refresh rate, one of the MLX90640 rates 0.5, 1, 2, 4, 8, 16, 32, "
                        "64 Hz (default: the scenario's, 4 Hz for the paper scenarios)")
    p.add_argument("--realtime", action="store_true",
                   help="free-running real time instead of lockstep (the plant advances on a wall-clock timer)")
    p.add_argument("--bag", type=Path, default=None,
                   help="record into this bag directory (default: bags/<UTC timestamp>; must not exist)")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder")
    p.add_argument("--record-topics", nargs="+", default=None, metavar="TOPIC",
                   help="topics the recorder records (names, '*' within a level, '**' any depth; "
                        "default: /clock /diagnostics /sls/**)")
    p.add_argument("--no-monitor", action="store_true", help="do not start the uq_monitor node")
    p.add_argument("--timeout", type=float, default=600.0,
                   help="give up (exit 1) if the run has not finished after this many wall seconds "
                        "(default: %(default)s)")
    p.add_argument("--log-dir", type=Path, default=None,
                   help="keep each node's output in this directory (default: a temporary one, shown on failure)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true",
                   help="print the run summary as JSON on stdout (with unanswered_ticks: ticks the plant "
                        "published without a power command, missing_ticks, monitor_missing_ticks: ticks "
                        "without a uq_monitor status, completion: the signal that "
                        "ended the run); exit status 0 = complete, 2 = complete but data missing, 1 = failed")


@dataclass
class Child:
    name: str
    argv: list
    log_path: Path
    proc: subprocess.Popen | None = None
    log_file: object = None

    def start(self, env):
        self.log_file = open(self.log_path, "w")
        self.proc = subprocess.Popen(self.argv, stdout=self.log_file, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=env, start_new_session=True)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 15.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL the process group; returns the exit code."""
        if self.proc is None:
            return None
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if self.proc.poll() is not None:
                break
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        self.log_file.close()
        return self.proc.returncode

    def tail(self, lines: int = 15) -> str:
        try:
            return "".join(self.log_path.read_text(errors="replace").splitlines(True)[-lines:])
        except OSError:
            return ""


@dataclass
class RunResult:
    ticks: int
    wall_s: float
    bag: str | None
    scenario: str
    exit_codes: dict = field(default_factory=dict)
    final_power_w: float | None = None
    interrupted: bool = False
    unanswered_ticks: list = field(default_factory=list)   # /clock seen, no power command
    missing_ticks: list = field(default_factory=list)      # neither /clock nor power seen
    completion: str = ""    # which signal ended the run: answers | plant log | last clock
    lockstep: bool = True
    monitor_missing_ticks: list = field(default_factory=list)   # ticks of the run without a monitor status

    @property
    def data_missing(self) -> bool:
        """Complete but with data missing (exit 2): a tick neither published nor answered as far as
        the runner saw, or an unanswered tick in lockstep. An interrupted run is never that."""
        if self.interrupted:
            return False
        return bool(self.missing_ticks) or (self.lockstep and bool(self.unanswered_ticks)) \
            or bool(self.monitor_missing_ticks)


def _start_condition(record_topics: list | None, monitor: bool) -> list[str]:
    """How many subscriptions each topic must have before the plant publishes tick 0.

    ``record_topics``: the recorder's topic patterns, or None without a recorder."""
    recorded = set()
    if record_topics is not None:
        from .recorder import startup_topics
        recorded = set(startup_topics(record_topics))
    counts = {FIELD_TOPIC: 1,                # camera
              IMAGE_TOPIC: 1 + monitor,      # controller (+ monitor)
              POWER_TOPIC: 2 + monitor}      # plant, runner (+ monitor)
    return format_topic_counts({topic: n + (topic in recorded) for topic, n in counts.items()})


def run(config="paper-gaussian", iterations=None, seed=None, noise=None, realtime=False, bag=None,
        record=True, monitor=True, timeout=600.0, log_dir=None, progress=True, record_topics=None,
        control_rate=None, monitor_noise=None) -> RunResult:
    """Run the graph (see the module docstring); ``noise`` / ``monitor_noise``: noise specs
    (``measurement_noise.parse_noise_spec``) for the camera / the monitor's assumption."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from sls_graph.geometry import control_period
    from sls_graph.node import create_subscription
    from sls_graph.stamps import stamp_to_ns, tick_of_stamp

    from .scenario import load_scenario, parse_scenario

    scenario = load_scenario(config)
    shared = {"iterations": iterations or scenario.iterations, "lockstep": not realtime}
    if control_rate is not None:
        shared["control_rate_hz"] = float(control_rate)
    camera = {}
    if seed is not None:
        camera["seed"] = seed
    if noise is not None:
        camera["noise"], params = parse_noise_spec(noise)
        camera["noise_parameters"] = list(params)
    overrides = dict(shared)
    if camera:
        overrides["thermal_camera"] = camera
    if monitor_noise is not None:
        name, params = parse_noise_spec(monitor_noise)
        overrides["uq_monitor"] = {"noise_model": name, "noise_model_parameters": list(params)}
    if record:
        from .recorder import DEFAULT_TOPICS
        record_topics = list(record_topics or DEFAULT_TOPICS)
    overrides["thermal_plant"] = {"wait_for_subscribers": _start_condition(record_topics if record else None,
                                                                           monitor)}
    if monitor and not realtime:   # lockstep at the monitor's pace: every tick gets its monitor status
        overrides["thermal_plant"]["monitor_max_lag"] = MONITOR_MAX_LAG
    if record:
        overrides["recorder"] = {"topics": record_topics}
    scenario = scenario.with_overrides(**overrides)
    parse_scenario(scenario.yaml_text)  # validate the overrides before any process starts
    n_ticks = scenario.iterations
    dt = control_period(scenario.control_rate_hz)

    tmp = tempfile.TemporaryDirectory(prefix="sls-uq-run-")
    params_file = Path(tmp.name) / f"{scenario.name}.yaml"
    params_file.write_text(scenario.yaml_text)
    logs = Path(log_dir) if log_dir else Path(tmp.name)
    logs.mkdir(parents=True, exist_ok=True)
    if record:
        bag = Path(bag) if bag else DEFAULT_BAG_ROOT / datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        if bag.exists():
            raise FileExistsError(f"bag directory {bag} already exists: choose another --bag")
        bag.parent.mkdir(parents=True, exist_ok=True)
    ros_args = ["--ros-args", "--params-file", str(params_file)]
    specs = []
    if record:
        specs.append(("recorder", [*NODE_COMMANDS["recorder"], *ros_args,
                                   "-p", f"recorder:bag:={bag}", "-p", f"recorder:scenario_file:={params_file}"]))
    if monitor:
        specs.append(("uq_monitor", [*NODE_COMMANDS["uq_monitor"], *ros_args]))
    specs += [(name, [*NODE_COMMANDS[name], *ros_args]) for name in ("pid_controller", "thermal_camera", "thermal_plant")]
    children = [Child(name, argv, logs / f"{name}.log") for name, argv in specs]

    stamps: set[int] = set()        # power commands (header stamps, ns)
    clock_ticks: set[int] = set()   # ticks the plant published
    last_clock_wall = [None]        # wall time /clock of the last tick arrived
    last_power = [None]
    interrupted = [False]

    def on_sigint(signum, frame):
        interrupted[0] = True

    rclpy.init(args=["--ros-args", "-r", "__node:=sls_uq_runner"])
    node = Node("sls_uq_runner")

    monitor_ticks: set[int] = set()   # ticks the monitor published a status for

    def on_status(msg):
        try:
            monitor_ticks.add(int(round(uq_wire.decode(msg)["tick"])))
        except uq_wire.WireError:
            pass

    in_run = [0]                    # distinct stamps of ticks 0 .. n_ticks - 1 among them

    def on_power(msg):
        ns = stamp_to_ns(msg.header.stamp)
        if ns not in stamps:
            stamps.add(ns)
            in_run[0] += 0 <= tick_of_stamp(ns, dt) < n_ticks
        last_power[0] = float(msg.effort[0]) if msg.effort else None

    def on_clock(msg):
        k = tick_of_stamp(stamp_to_ns(msg.clock), dt)
        clock_ticks.add(k)
        if k == n_ticks - 1 and last_clock_wall[0] is None:
            last_clock_wall[0] = time.monotonic()

    create_subscription(node, POWER_TOPIC, on_power)
    create_subscription(node, CLOCK_TOPIC, on_clock, not realtime)
    if monitor:
        create_subscription(node, UQ_STATUS_TOPIC, on_status)
    plant_log = next(c for c in children if c.name == "thermal_plant").log_path
    log_pos = [0]

    def plant_complete() -> bool:
        """The plant's "run complete" line is in its log (read incrementally)."""
        start = max(0, log_pos[0] - len(COMPLETE_LINE))   # overlap: a line split between two reads
        try:
            with open(plant_log, "rb") as f:
                f.seek(start)
                text = f.read()
        except OSError:
            return False
        log_pos[0] = start + len(text)
        return COMPLETE_LINE.encode() in text

    def answered() -> int:
        return in_run[0]      # (counted as they arrive: the loop asks after every callback)

    completion = ""
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    env = dict(os.environ)
    old_handlers = {s: signal.signal(s, on_sigint) for s in (signal.SIGINT, signal.SIGTERM)}
    bar = None
    t0 = time.monotonic()
    failure = None
    try:
        for child in children:
            child.start(env)
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=n_ticks, desc=f"{scenario.name}", unit="tick", file=sys.stderr, leave=False)
        next_log_check = 0.0
        while not interrupted[0]:
            executor.spin_once(timeout_sec=0.1)
            done = answered()
            if bar is not None and done > bar.n:
                bar.update(done - bar.n)
            if done >= n_ticks:
                completion = "answers"
                break
            now = time.monotonic()
            if now >= next_log_check:
                next_log_check = now + 0.25
                if plant_complete():
                    completion = "plant log"
                    break
            if realtime and last_clock_wall[0] is not None and now - last_clock_wall[0] > dt + ANSWER_GRACE_S:
                completion = "last clock"
                break
            dead = [c for c in children if not c.alive()]
            if dead:
                failure = f"{dead[0].name} exited early with code {dead[0].proc.returncode}"
                break
            if time.monotonic() - t0 > timeout:
                failure = f"run did not finish {n_ticks} ticks within {timeout} s ({len(stamps)} done)"
                break
        # let the monitor and recorder take the last tick's messages (and late answers arrive)
        settle = time.monotonic() + 0.5
        late = time.monotonic() + (ANSWER_GRACE_S if completion and completion != "answers" else 0.0)
        while time.monotonic() < settle or (time.monotonic() < late and answered() < n_ticks):
            executor.spin_once(timeout_sec=0.05)
        until = time.monotonic() + MONITOR_GRACE_S
        while monitor and not interrupted[0] and failure is None and time.monotonic() < until \
                and len(monitor_ticks & set(range(n_ticks))) < n_ticks:
            executor.spin_once(timeout_sec=0.05)
    finally:
        if bar is not None:
            bar.close()
        codes = {}
        for child in reversed(children):  # plant first, recorder last
            codes[child.name] = child.stop()
        for s, h in old_handlers.items():
            signal.signal(s, h)
        executor.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown()
    bad = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT)}
    if failure is None and bad:
        failure = "processes did not exit cleanly: " + ", ".join(f"{n}={c}" for n, c in bad.items())
    if failure is not None:
        details = "\n".join(f"--- {c.name} ({c.log_path}) ---\n{c.tail()}" for c in children)
        if log_dir is None:
            tmp_keep = Path(tempfile.mkdtemp(prefix="sls-uq-run-logs-"))
            for c in children:
                if c.log_path.exists():
                    (tmp_keep / c.log_path.name).write_text(c.log_path.read_text(errors="replace"))
            details += f"\n(node logs kept in {tmp_keep})"
        tmp.cleanup()
        raise RuntimeError(f"sls-uq run: {failure}\n{details}")
    tmp.cleanup()
    power_ticks = {tick_of_stamp(ns, dt) for ns in stamps}
    if interrupted[0]:
        seen = set(range(max(clock_ticks | power_ticks, default=-1) + 1))
    else:
        seen = set(range(n_ticks))
    return RunResult(ticks=len(power_ticks & seen), wall_s=time.monotonic() - t0,
                     bag=str(bag) if record else None, scenario=scenario.name, exit_codes=codes,
                     final_power_w=last_power[0], interrupted=interrupted[0],
                     unanswered_ticks=sorted((clock_ticks - power_ticks) & seen),
                     missing_ticks=sorted(seen - clock_ticks - power_ticks),
                     completion=completion or ("interrupted" if interrupted[0] else ""), lockstep=not realtime,
                     monitor_missing_ticks=sorted(seen - monitor_ticks) if monitor else [])


def main(args) -> int:
    try:
        result = run(config=args.config, iterations=args.iterations, seed=args.seed, noise=args.noise,
                     realtime=args.realtime, bag=args.bag, record=not args.no_record,
                     monitor=not args.no_monitor, timeout=args.timeout, log_dir=args.log_dir,
                     progress=not args.no_progress and not args.json, record_topics=args.record_topics,
                     control_rate=args.control_rate, monitor_noise=args.monitor_noise)
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError) as exc:
        print(f"sls-uq run: {exc}" if not str(exc).startswith("sls-uq run") else str(exc), file=sys.stderr)
        return 1
    summary = {"scenario": result.scenario, "ticks": result.ticks, "wall_s": round(result.wall_s, 3),
               "bag": result.bag, "final_power_w": result.final_power_w, "interrupted": result.interrupted,
               "exit_codes": result.exit_codes, "completion": result.completion,
               "unanswered_ticks": result.unanswered_ticks, "missing_ticks": result.missing_ticks,
               "monitor_missing_ticks": result.monitor_missing_ticks, "data_missing": result.data_missing}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        state = "interrupted after" if result.interrupted else "completed"
        print(f"{result.scenario}: {state} {result.ticks} ticks in {result.wall_s:.1f} s"
              + (f", final laser power {result.final_power_w:.3f} W" if result.final_power_w is not None else "")
              + (f"; bag: {result.bag}" if result.bag else ""))
        if result.unanswered_ticks:
            print(f"{len(result.unanswered_ticks)} unanswered tick(s) (published, no power command; "
                  f"the plant applied the latest command): {_tick_list(result.unanswered_ticks)}")
        if result.missing_ticks:
            print(f"data missing: no /clock and no power command seen for tick(s) "
                  f"{_tick_list(result.missing_ticks)}", file=sys.stderr)
        if result.monitor_missing_ticks:
            print(f"data missing: the uq_monitor published no status for {len(result.monitor_missing_ticks)} "
                  f"tick(s) of the run: {_tick_list(result.monitor_missing_ticks)}", file=sys.stderr)
    return EXIT_DATA_MISSING if result.data_missing else 0


def _tick_list(ticks: list, limit: int = 20) -> str:
    shown = ", ".join(str(k) for k in ticks[:limit])
    return shown + (f", ... ({len(ticks)} in all)" if len(ticks) > limit else "")
