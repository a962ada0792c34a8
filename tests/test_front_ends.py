"""Command-line front ends (issue #14, items 4 and 7).

- Node start-up errors: a command-line parameter value of the wrong type, a missing or garbled
  params file → exit 2 and one "[FATAL] <node>: ..." line naming the parameter or the file, no
  traceback (every node starts through ``sls_graph.node.run_node``).
- ``--help`` of every node executable lists its parameters and starts no node.
- ``sls-uq <command> --bogus`` reports the error with the sub-command's usage.
- The bundled ``ros2`` front end's ``topic list | echo | hz`` against an in-process publisher.

The subprocesses inherit the per-process ROS_DOMAIN_ID that conftest.py sets."""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "sls_uq_monitor" / "sls_uq_monitor" / "scenarios" / "paper_gaussian.yaml"
TIMEOUT = 60

NODES = [  # package, executable, parameters its help must list
    ("sls_pid_controller", "pid_controller", ["kp", "ki", "kd", "setpoint", "safe_power", "control_rate_hz"]),
    ("sls_thermal_plant", "thermal_plant", ["density", "conductivity", "laser_p_max", "resend_timeout",
                                            "lockstep"]),
    ("sls_thermal_plant", "thermal_camera", ["noise", "noise_parameters", "seed", "iterations"]),
    ("sls_uq_monitor", "uq_monitor", ["method", "size", "error_limit", "scenario"]),
    ("sls_uq_monitor", "recorder", ["bag", "topics", "chunk_size", "compress"]),
]


def _ros2_run(package, executable, *args, timeout=TIMEOUT):
    return subprocess.run(["ros2", "run", package, executable, *args], capture_output=True, text=True,
                          timeout=timeout)


def _assert_fatal(proc, *words):
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr
    fatal = [line for line in proc.stderr.splitlines() if line.startswith("[FATAL]")]
    assert len(fatal) == 1, proc.stderr
    for w in words:
        assert w in fatal[0], (w, fatal[0])
    return fatal[0]


# ------------------------------------------------------------------ parameters and params files

def test_wrong_type_override_exits_2_naming_the_parameter():
    # rcl keeps the string next to the file's double and rclpy reads the double: on the original
    # code the node started with kp = 0.1 (and the subprocess timed out)
    proc = _ros2_run("sls_pid_controller", "pid_controller", "--ros-args", "--params-file", str(SCENARIO),
                     "-p", "pid_controller:kp:=abc", timeout=30)
    line = _assert_fatal(proc, "pid_controller", "'kp'", "abc", "double")
    assert "controller ready" not in proc.stderr + proc.stdout, line


def test_wrong_type_override_without_node_prefix_and_for_a_shared_parameter():
    proc = _ros2_run("sls_thermal_plant", "thermal_camera", "--ros-args", "--params-file", str(SCENARIO),
                     "-p", "control_rate_hz:=fast", timeout=30)
    _assert_fatal(proc, "thermal_camera", "'control_rate_hz'", "fast")


def _start_until(argv, wanted, timeout=30):
    """Start ``argv``, collect its output lines until one contains ``wanted``, stop it (SIGINT)."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = []
    timer = threading.Timer(timeout, proc.send_signal, (signal.SIGINT,))
    timer.start()
    try:
        for line in proc.stdout:
            seen.append(line)
            if wanted in line:
                break
    finally:
        timer.cancel()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return "".join(seen)


def test_right_type_override_is_applied_and_an_unknown_name_is_warned_about():
    # the check must not reject what rcl types as a double (1e-3 is a string to PyYAML, not to rcl);
    # a misspelt name is ignored by rcl, so the node warns (on the original code: no warning)
    out = _start_until(["ros2", "run", "sls_pid_controller", "pid_controller", "--ros-args",
                        "--params-file", str(SCENARIO), "-p", "pid_controller:kp:=1e-3",
                        "-p", "pid_controller:kpp:=1.0"], "no parameter 'kpp'")
    assert "controller ready: Kp=0.001" in out, out
    assert "[WARN]" in out and "no parameter 'kpp' (-p pid_controller:kpp:=1.0): ignored" in out, out


def test_missing_params_file_exits_2_naming_the_file(tmp_path):
    missing = tmp_path / "no_such_scenario.yaml"
    proc = _ros2_run("sls_pid_controller", "pid_controller", "--ros-args", "--params-file", str(missing))
    _assert_fatal(proc, "pid_controller", "cannot read params file", str(missing))


@pytest.mark.parametrize("text", [
    "pid_controller:\n  ros__parameters:\n    kp: [0.1, 0.2\n    ki: 0.05\n",  # YAML syntax error
    "pid_controller:\n  ros__parameters:\n    kp:\n",  # valid YAML, but rcl: "No value at line 3"
], ids=["yaml-syntax", "rcl-rejects"])
def test_garbled_params_file_exits_2_naming_the_file(tmp_path, text):
    bad = tmp_path / "garbled.yaml"
    bad.write_text(text)
    proc = _ros2_run("sls_pid_controller", "pid_controller", "--ros-args", "--params-file", str(bad))
    _assert_fatal(proc, "pid_controller", "cannot parse params file", str(bad))


def test_every_node_reports_an_unreadable_params_file(tmp_path):
    missing = tmp_path / "nope.yaml"
    for package, executable, _ in NODES:
        proc = _ros2_run(package, executable, "--ros-args", "--params-file", str(missing))
        _assert_fatal(proc, executable, str(missing))


def test_parameter_sources_reads_only_ros_args():
    from sls_graph.params import parameter_sources
    argv = ["exe", "--flag", "-p", "x:=1", "--ros-args", "--params-file", "a.yaml", "-p", "n:kp:=abc",
            "--param", "ki:=2", "--", "-p", "y:=3"]
    assert parameter_sources(argv) == [("file", "a.yaml"), ("rule", ("n", "kp", "abc", "n:kp:=abc")),
                                       ("rule", (None, "ki", "2", "ki:=2"))]


# ------------------------------------------------------------------ --help

@pytest.mark.parametrize("package,executable,names", NODES, ids=[n[1] for n in NODES])
def test_node_help_lists_parameters_and_exits_0(package, executable, names):
    proc = _ros2_run(package, executable, "--help", timeout=30)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert out.startswith(f"usage: {executable}"), out[:300]
    assert "--ros-args" in out and "--params-file" in out and ":=VALUE" in out
    for name in names:
        assert f"\n  {name}  " in out, (name, out)
    assert "[INFO]" not in proc.stderr  # no node was started


def test_help_lists_the_params_the_node_declares():
    import rclpy

    from sls_graph.params import format_params_help, shared_params
    from sls_pid_controller.controller_node import PidControllerNode, controller_param_list
    listed = shared_params() + controller_param_list()
    ctx = rclpy.Context()   # a private context: the default one stays uninitialised for the test below
    rclpy.init(context=ctx)
    node = PidControllerNode(context=ctx)
    try:   # what main() passes to run_node for --help is exactly what the node declares (besides rclpy's own)
        own = {"use_sim_time", "start_type_description_service"}
        assert sorted(p.name for p in listed) == sorted(n for n in node._parameters if n not in own)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    text = format_params_help("pid_controller", "pid_controller", listed)
    assert "kp  double  default 0.1  [0.0, 1e+06]" in text
    assert "Proportional gain (W/degC)" in text


def test_run_node_help_creates_no_context(capsys):
    import rclpy

    from sls_graph.node import run_node
    from sls_graph.params import Param

    class Never:
        def __init__(self):
            raise AssertionError("the node must not be constructed for --help")

    assert run_node(Never, ["never", "-h"], name="never", params=[Param("gain", 1.0, "A gain", 0.0, 2.0)]) == 0
    assert not rclpy.ok()
    assert "gain  double  default 1.0  [0.0, 2.0]" in capsys.readouterr().out


# ------------------------------------------------------------------ sls-uq

@pytest.mark.parametrize("argv,usage", [
    (["run", "--bogus"], "usage: sls-uq run"),
    (["propagate", "--bogus"], "usage: sls-uq propagate"),
    (["bag", "info", "x.bag", "--bogus"], "usage: sls-uq bag info"),
])
def test_sls_uq_subcommand_error_shows_the_subcommand_usage(argv, usage):
    proc = subprocess.run([sys.executable, "-m", "sls_uq_monitor", *argv], capture_output=True, text=True,
                          timeout=TIMEOUT)
    assert proc.returncode == 2, proc.stderr
    assert usage in proc.stderr, proc.stderr
    assert "unrecognized arguments: --bogus" in proc.stderr


def test_a_reader_that_goes_away_is_no_traceback():
    """`sls-uq bag info B | head -1`: the pipe closes after the first line; no traceback."""
    bag = Path(__file__).resolve().parents[1] / "bags" / "example"
    proc = subprocess.Popen([sys.executable, "-m", "sls_uq_monitor", "bag", "info", str(bag)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0)
    proc.stdout.read(1)
    proc.stdout.close()
    _, err = proc.communicate(timeout=TIMEOUT)
    assert b"Traceback" not in err and b"BrokenPipe" not in err, err.decode()


# ------------------------------------------------------------------ ros2 topic

@pytest.fixture()
def talker():
    """An in-process publisher of std_msgs/String on /x at 20 Hz (wall clock)."""
    import rclpy
    from std_msgs.msg import String
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("front_end_talker", context=ctx)
    pub = node.create_publisher(String, "/x", 10)
    stop = threading.Event()

    def loop():
        i, t = 0, time.monotonic()
        while not stop.is_set():
            pub.publish(String(data=f"hello {i}"))
            i += 1
            t += 0.05
            stop.wait(max(0.0, t - time.monotonic()))

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    yield
    stop.set()
    th.join(timeout=5)
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def _ros2(*args, timeout=TIMEOUT):
    return subprocess.run(["ros2", *args], capture_output=True, text=True, timeout=timeout)


def test_ros2_topic_list_shows_a_running_publisher(talker):
    proc = _ros2("topic", "list", "-t")
    assert proc.returncode == 0, proc.stderr
    assert "/x [std_msgs/msg/String]" in proc.stdout.splitlines(), proc.stdout


def test_ros2_topic_echo_once_prints_one_message(talker):
    proc = _ros2("topic", "echo", "/x", "--once", "--timeout", "30")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[-1] == "---" and lines.count("---") == 1, proc.stdout
    assert lines[0].startswith("data: hello "), proc.stdout


def test_ros2_topic_echo_n(talker):
    proc = _ros2("topic", "echo", "/x", "std_msgs/msg/String", "-n", "3", "--timeout", "30")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("data: hello ") == 3, proc.stdout


def test_ros2_topic_hz_reports_the_publishers_rate(talker):
    proc = subprocess.Popen(["ros2", "topic", "hz", "/x", "--window", "20"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    rates = []
    try:
        deadline = time.monotonic() + 30
        for line in proc.stdout:
            if line.startswith("average rate:"):
                rates.append(float(line.split(":")[1]))
            if len(rates) >= 3 or time.monotonic() > deadline:
                break
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert rates, proc.stderr.read() if proc.stderr else ""
    # a functional check, not a timing test: 20 Hz within a generous band
    assert 10.0 < rates[-1] < 30.0, rates
