"""Issue #14, "Two hosts": the printer side (thermal_plant + thermal_camera) and the workstation
side (pid_controller + uq_monitor) on two "hosts" -- two network namespaces joined by a veth pair --
with Fast DDS discovering across the link (SPDP multicast over the veth).

Set-up (root only; skipped otherwise or when `ip netns add` fails):

    printer ns  <pid>p: lo up, veth vp<pid> 10.231.0.1/30, multicast on, route 224.0.0.0/4 dev vp<pid>
    workstation <pid>w: lo up, veth vw<pid> 10.231.0.2/30, multicast on, route 224.0.0.0/4 dev vw<pid>

Every process runs with ``ip netns exec <ns> ...``, ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET (conftest's
LOCALHOST would keep discovery on lo), the test process's own ROS_DOMAIN_ID (conftest), and
FASTDDS_BUILTIN_TRANSPORTS=UDPv4: the namespaces share /dev/shm, so Fast DDS's shared-memory
transport could otherwise carry data past a cut link, which two real hosts cannot do. Nothing
leaves the namespaces: they hold only lo and the veth pair.

The run is real time (lockstep false) at 16 Hz. The test checks, from a probe node in each
namespace and the plant's log:
1. power commands reach the printer side across the link;
2. after ``ip link set vp<pid> down`` the plant applies 0 W within 1.5 s of the cut (its
   command_timeout is 1.0 s; measured from the plant's log line timestamp), no command crosses the
   cut link, the plant's ROI temperature falls, and the monitor flags the gap (MISSED_FRAMES in
   /sls/uq/status or a WARN "camera frames" diagnostic: it sees the gap on the first frame after it);
3. after ``ip link set vp<pid> up`` power commands reach the plant again within a few seconds.
"""
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
PROBE = HERE / "two_hosts_probe.py"
IP = "/usr/sbin/ip" if os.path.exists("/usr/sbin/ip") else (shutil.which("ip") or "ip")
RATE_HZ = 16.0
ITERATIONS = 1600          # 100 s at 16 Hz: the plant never finishes before the test ends (~35 s)
MISSED_FRAMES = 8          # sls_graph.uq_wire.MISSED_FRAMES
ZERO_LINE = re.compile(r"\[(\d+\.\d+)\] \[thermal_plant\]: no power command for [0-9.]+ s: applying 0 W")


def _ip(*args, check=True):
    return subprocess.run([IP, *args], check=check, capture_output=True, text=True, timeout=10)


class TwoHosts:
    def __init__(self, tmp: Path):
        tag = str(os.getpid())
        self.tmp = tmp
        self.printer, self.workstation = f"sls{tag}p", f"sls{tag}w"
        self.veth = {self.printer: f"vp{tag}", self.workstation: f"vw{tag}"}
        self.addr = {self.printer: "10.231.0.1/30", self.workstation: "10.231.0.2/30"}
        self.procs: list[subprocess.Popen] = []
        self.files = []
        self.created: list[str] = []
        self.env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET",
                        FASTDDS_BUILTIN_TRANSPORTS="UDPv4", PYTHONUNBUFFERED="1",
                        ROS_LOG_DIR=str(tmp / "ros_log"))
        self.env.pop("ROS_STATIC_PEERS", None)
        self.env.pop("ROS_LOCALHOST_ONLY", None)

    # -- network ------------------------------------------------------------------------------
    def create(self):
        for ns in (self.printer, self.workstation):
            _ip("netns", "add", ns)
            self.created.append(ns)
        p, w = self.printer, self.workstation
        _ip("-n", p, "link", "add", self.veth[p], "type", "veth", "peer", "name", self.veth[w], "netns", w)
        for ns in (p, w):
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", self.addr[ns], "dev", self.veth[ns])
            _ip("-n", ns, "link", "set", self.veth[ns], "multicast", "on")
            _ip("-n", ns, "link", "set", self.veth[ns], "up")
            self.add_multicast_route(ns)

    def add_multicast_route(self, ns):
        # A link going down drops its routes; the kernel restores only the connected /30 on up.
        _ip("-n", ns, "route", "replace", "224.0.0.0/4", "dev", self.veth[ns])

    def link(self, ns, state):
        _ip("-n", ns, "link", "set", self.veth[ns], state)
        if state == "up":
            for side in (self.printer, self.workstation):
                self.add_multicast_route(side)

    def destroy(self):
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 5
        for proc in self.procs:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(timeout=5)
        for f in self.files:
            f.close()
        for ns in self.created:   # deleting a namespace deletes its end of the veth, and the pair
            _ip("netns", "del", ns, check=False)

    # -- processes ----------------------------------------------------------------------------
    def start(self, ns, name, argv) -> Path:
        log = self.tmp / f"{name}.log"
        f = open(log, "w")
        self.files.append(f)
        self.procs.append(subprocess.Popen([IP, "netns", "exec", ns, *argv], stdout=f, stderr=subprocess.STDOUT,
                                           stdin=subprocess.DEVNULL, env=self.env, start_new_session=True))
        return log

    def check_alive(self):
        for proc in self.procs:
            if proc.poll() is not None:
                raise AssertionError(f"{proc.args} exited with {proc.returncode}:\n{self.logs()}")

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n" + p.read_text()[-3000:] for p in sorted(self.tmp.glob("*.log")))


def _remove_stale_namespaces():
    """Namespaces left by an earlier run of this test that was killed before its finalizer ran
    (named after a pytest pid that is gone, or after ours: pid reuse): their processes and them."""
    listing = _ip("netns", "list", check=False).stdout
    for name in re.findall(r"^(sls(\d+)[pw])\b", listing, flags=re.M):
        ns, pid = name[0], int(name[1])
        if pid != os.getpid():
            try:
                os.kill(pid, 0)
                continue          # that test is still running
            except ProcessLookupError:
                pass
            except PermissionError:
                continue
        for stale in _ip("netns", "pids", ns, check=False).stdout.split():
            try:
                os.kill(int(stale), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        _ip("netns", "del", ns, check=False)


@pytest.fixture
def two_hosts(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("needs root (network namespaces)")
    _remove_stale_namespaces()
    hosts = TwoHosts(tmp_path)
    try:
        try:
            _ip("netns", "add", hosts.printer)
        except (subprocess.CalledProcessError, OSError) as exc:
            pytest.skip(f"`ip netns add` failed: {getattr(exc, 'stderr', '') or exc}")
        _ip("netns", "del", hosts.printer)
        hosts.create()
        yield hosts
    finally:
        hosts.destroy()


def _read_probe(path: Path):
    """[(wall time, topic, payload)] from a probe's output."""
    out = []
    for line in path.read_text().splitlines():
        parts = line.split(" ", 2)
        if len(parts) == 3 and re.fullmatch(r"\d+\.\d+", parts[0]):
            out.append((float(parts[0]), parts[1], parts[2]))
    return out


def _wait(predicate, timeout, hosts, what):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        hosts.check_alive()
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}\n{hosts.logs()}")
        time.sleep(0.05)


def test_two_hosts_cut_and_restore(two_hosts, tmp_path):
    from sls_graph.topics import FIELD_TOPIC, IMAGE_TOPIC, POWER_TOPIC, format_topic_counts
    from sls_uq_monitor.scenario import load_scenario

    hosts = two_hosts
    p, w = hosts.printer, hosts.workstation
    # Start condition: camera on the field; controller + monitor on the image (across the link);
    # plant + monitor (across the link) + the printer-side probe on the power.
    scenario = load_scenario("paper-gaussian").with_overrides(
        lockstep=False, control_rate_hz=RATE_HZ, iterations=ITERATIONS,
        thermal_plant={"wait_for_subscribers": format_topic_counts({FIELD_TOPIC: 1, IMAGE_TOPIC: 2, POWER_TOPIC: 3})})
    params = tmp_path / "two_hosts.yaml"
    params.write_text(scenario.yaml_text)
    ros_args = ["--ros-args", "--params-file", str(params)]

    probe_p = hosts.start(p, "probe_printer", [sys.executable, str(PROBE), "/sls/laser/power", "/sls/plant/roi_temperature"])
    probe_w = hosts.start(w, "probe_workstation", [sys.executable, str(PROBE), "/sls/uq/status", "/diagnostics"])
    _wait(lambda: "ready" in probe_p.read_text() and "ready" in probe_w.read_text(), 20, hosts, "the probes")
    hosts.start(w, "uq_monitor", ["ros2", "run", "sls_uq_monitor", "uq_monitor", *ros_args])
    hosts.start(w, "pid_controller", ["ros2", "run", "sls_pid_controller", "pid_controller", *ros_args])
    hosts.start(p, "thermal_camera", ["ros2", "run", "sls_thermal_plant", "thermal_camera", *ros_args])
    plant_log = hosts.start(p, "thermal_plant", ["ros2", "run", "sls_thermal_plant", "thermal_plant", *ros_args])

    def powers(after=0.0):
        return [(t, float(v)) for t, topic, v in _read_probe(probe_p) if topic == "/sls/laser/power" and t > after]

    def roi(after=0.0, before=float("inf")):
        return [(t, float(v)) for t, topic, v in _read_probe(probe_p)
                if topic == "/sls/plant/roi_temperature" and after < t < before]

    # (1) the loop runs across the link: 5 s of commands (80 at 16 Hz) reach the printer side.
    _wait(lambda: "start condition met" in plant_log.read_text(), 45, hosts, "the plant's start condition")
    t_start = time.time()
    _wait(lambda: len(powers(t_start)) >= 80, 20, hosts, "80 power commands on the printer side")
    assert any(v > 0.0 for _, v in powers(t_start)), "the controller commanded only 0 W"
    zero_lines_before = len(ZERO_LINE.findall(plant_log.read_text()))

    # (2) cut the link on the printer side.
    t_cut = time.time()
    hosts.link(p, "down")
    t_cut_done = time.time()

    def zero_after_cut():
        found = ZERO_LINE.findall(plant_log.read_text())
        return [float(t) for t in found[zero_lines_before:] if float(t) > t_cut] or None
    t_zero = _wait(zero_after_cut, 5, hosts, "the plant's 'applying 0 W' line after the cut")[0]
    time.sleep(max(0.0, t_cut + 4.0 - time.time()))
    late = [t for t, _ in powers(t_cut_done + 0.2)]
    roi_at_zero = roi(t_zero - 0.3, t_zero + 0.3)
    roi_late = roi(t_cut + 3.5, t_cut + 4.0)

    # (3) restore the link.
    t_restore = time.time()
    hosts.link(p, "up")
    t_resume = _wait(lambda: [t for t, _ in powers(t_restore)] or None, 15, hosts,
                     "power commands on the printer side after restoring the link")[0]

    def flagged():
        for t, topic, payload in _read_probe(probe_w):
            if t <= t_cut:
                continue
            if topic == "/sls/uq/status" and int(payload) & MISSED_FRAMES:
                return t
            if topic == "/diagnostics" and payload.startswith("1 ") and "missing" in payload:
                return t
        return None
    t_flag = _wait(flagged, 15, hosts, "the monitor's MISSED_FRAMES flag / camera-frames WARN")
    _wait(lambda: len(powers(t_restore)) >= 32, 15, hosts, "2 s of power commands after restoring the link")
    hosts.check_alive()

    cut_to_zero, resume, cut_to_flag = t_zero - t_cut, t_resume - t_restore, t_flag - t_cut
    print(f"two hosts: cut -> 0 W {cut_to_zero:.3f} s, cut -> monitor flag {cut_to_flag:.3f} s "
          f"(restore after {t_restore - t_cut:.3f} s), restore -> commands {resume:.3f} s")
    assert 0.5 <= cut_to_zero <= 1.5, f"0 W {cut_to_zero:.3f} s after the cut (issue: within 1.5 s)"
    assert not late, f"{len(late)} power command(s) crossed the cut link:\n{hosts.logs()}"
    assert roi_at_zero and roi_late, "no ROI temperature on the printer side around the cut"
    assert roi_late[-1][1] < max(v for _, v in roi_at_zero) - 0.05, (
        f"ROI temperature did not fall at 0 W: {roi_at_zero[-1][1]:.3f} -> {roi_late[-1][1]:.3f} degC")
    assert resume < 10.0, f"commands resumed {resume:.3f} s after restoring the link"
    assert cut_to_flag < 20.0
