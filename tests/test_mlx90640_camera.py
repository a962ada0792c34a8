"""ADC-level MLX90640 camera (sls_thermal_plant.mlx90640_camera): image -> raw subpage frames ->
conversion round trip, auxiliary words, pixel noise, the nominal loop. Pure (no ROS)."""
import numpy as np
import pytest

from sls_graph.geometry import specimen_roi_mask
from sls_pid_controller.pid import PidConfig, PidState, pid_step
from sls_thermal_plant import mlx90640 as mlx
from sls_thermal_plant import mlx90640_camera as mc
from sls_thermal_plant.camera_model import CameraConfig, ThermalCamera
from sls_thermal_plant.plant_model import HeatBedPlant


def _fields():
    rng = np.random.default_rng(5)
    yield "uniform 25", np.full((24, 32), 25.0)
    yield "ramp -30..290", np.linspace(-30.0, 290.0, 768).reshape(24, 32)
    yield "random 20..250", rng.uniform(20.0, 250.0, (24, 32))
    yield "hot 170", 170.0 + rng.normal(0.0, 3.0, (24, 32))


def _half_step(cam, frame, x, pixels):
    """max(|To(x + 1/2) - To(x)|, |To(x) - To(x - 1/2)|): what rounding x to an integer can
    change the (monotone) conversion by."""
    ctrl, sub = int(frame[832]), int(frame[833])
    aux = mlx._Aux(cam.params, frame.astype(float), ctrl, sub, mlx._mode(ctrl, None),
                   cam.config.conversion_emissivity, cam.config.conversion_tr)
    c = mc._pixel_setup(cam.params, pixels)
    t = mc._forward(cam.params, aux, x, c)
    return np.maximum(np.abs(mc._forward(cam.params, aux, x + 0.5, c) - t),
                      np.abs(t - mc._forward(cam.params, aux, x - 0.5, c)))


def _check_round_trip(cam, img):
    """Every pixel: |conversion(raw) - img| <= what half a count changes the pixel's To by."""
    raw = cam.render(img)
    conv = cam.convert(raw)
    worst = 0.0
    for s in (0, 1):
        out, x, pixels = cam._render_words(img, s)
        assert np.array_equal(raw[s][:768][pixels], mc._u16(np.round(x))[:]), "pixel words are round(x)"
        half = _half_step(cam, out, x, pixels)
        err = np.abs(conv.reshape(-1)[pixels] - img.reshape(-1)[pixels])
        assert np.all(err <= half + 1e-9), (s, np.max(err / half))
        worst = max(worst, float(np.max(err / half)))
    return worst


@pytest.mark.parametrize("pattern", ["chess", "interleaved"])
@pytest.mark.parametrize("ta, vdd", [(None, None), (31.0, 3.25)])
def test_round_trip_every_pixel_within_the_quantisation_step(pattern, ta, vdd):
    cam = mc.AdcCamera(mc.AdcCameraConfig(netd=0.0, pattern=pattern, ta=ta, vdd=vdd))
    worst = []
    for _name, img in _fields():
        worst.append(_check_round_trip(cam, img))
    # the rounding is real: somewhere a pixel is off by most of half a step
    assert max(worst) > 0.9


def test_real_words_convert_back_exactly_on_the_scalar_path(params):
    # the inverse, checked with the conversion's other (per-pixel, scalar) code path
    cam = mc.AdcCamera(mc.AdcCameraConfig(netd=0.0, emissivity=0.93, tr=15.0))
    img = np.linspace(0.0, 280.0, 768)
    for s in (0, 1):
        out, x, pixels = cam._render_words(img, s)
        words = [float(w) for w in out]
        for k in range(0, len(pixels), 23):
            words[pixels[k]] = x[k] + 65536.0 * (x[k] < 0)          # two's complement of a real word
            t = mlx.pixel_temperature(params, words, int(pixels[k]), 0.93, 15.0)
            assert t == pytest.approx(img[pixels[k]], abs=1e-8)


def test_the_quantisation_step_is_one_count(params):
    cam = mc.AdcCamera(mc.AdcCameraConfig(netd=0.0))
    out, x, pixels = cam._render_words(np.full(768, 25.0), 0)
    step = mc.quantisation_step(params, out, x, pixels)
    k = 10
    f = out.astype(float)
    lo, hi = f.copy(), f.copy()
    lo[pixels[k]], hi[pixels[k]] = (x[k] - 0.5) % 65536, (x[k] + 0.5) % 65536
    d = mlx.pixel_temperature(params, list(hi), int(pixels[k])) - mlx.pixel_temperature(params, list(lo), int(pixels[k]))
    assert step[k] == pytest.approx(abs(d), rel=1e-9)
    # the shipped device is read at 16-bit resolution (control register bits 10..11 = 0): ~1 degC/count
    assert 0.5 < np.median(step) < 1.5


def test_auxiliary_words_encode_the_chosen_ta_and_vdd(params):
    tmpl = mlx.load_frames()[0]
    for ta, vdd in [(20.0, 3.3), (31.0, 3.25), (60.0, 3.4)]:
        for sub in (0, 1):
            f = mc.encode_aux(params, tmpl, sub, ta=ta, vdd=vdd, pattern="chess", refresh_rate_hz=8.0)
            assert f[833] == sub and int(f[832]) & 0x1000 and (int(f[832]) >> 7) & 7 == 4
            v, t = mlx.vdd(params, f), mlx.ta(params, f)
            # within half the change one count of the VDD / PTAT word makes
            g = f.astype(float)
            g[810] += 1
            assert abs(v - vdd) <= 0.5 * abs(mlx.vdd(params, g) - v) + 1e-12
            g = f.astype(float)
            g[800] += 1
            assert abs(t - ta) <= 0.5 * abs(mlx.ta(params, g) - t) + 1e-9
            # compensation pixels: the template's compensated CP signal, to half a count
            ctrl = int(f[832])
            a_new = mlx._Aux(params, f.astype(float), ctrl, sub, 1, 0.95, None)
            a_old = mlx._Aux(params, tmpl.astype(float), ctrl, sub, 1, 0.95, None)
            assert abs(a_new.pix_os_cp - a_old.pix_os_cp) <= 0.5 * a_new.kgain + 1e-9
            # everything else is the template's
            keep = np.ones(834, bool)
            keep[[800, 810, 776, 808, 832, 833]] = False
            assert np.array_equal(f[keep], tmpl[keep])
    f = mc.encode_aux(params, tmpl, 1, pattern="interleaved")
    assert not int(f[832]) & 0x1000 and np.array_equal(f[:832], tmpl[:832])   # None: template's words
    with pytest.raises(mlx.Mlx90640Error, match="Vdd: word .* outside"):
        mc.encode_aux(params, tmpl, 0, vdd=100.0)


def test_netd_figure_and_its_scaling():
    assert mc.netd(1.0) == pytest.approx(0.1)                    # datasheet: 0.1 K rms at 1 Hz
    assert mc.netd(4.0) == pytest.approx(0.2) and mc.netd(64.0) == pytest.approx(0.8)
    assert mc.AdcCameraConfig(image_rate_hz=4.0).netd_k == pytest.approx(0.1 * np.sqrt(8.0))
    with pytest.raises(mlx.Mlx90640Error, match="refresh_rate_hz must be one of"):
        mc.AdcCameraConfig(image_rate_hz=64.0)                   # the device would need 128 Hz


def test_pixel_noise_at_the_netd():
    # a large NETD (3 K, ~3 counts) so that rounding is additive U(-1/2, 1/2) noise (Widrow):
    # per-pixel error variance = NETD^2 + step^2 / 12 at a 25 degC scene
    cam = mc.AdcCamera(mc.AdcCameraConfig(netd=3.0, seed=4))
    quiet = mc.AdcCamera(mc.AdcCameraConfig(netd=0.0))
    img = np.full((24, 32), 25.0)
    n = 400
    errs = np.array([cam.frame(img, k)[1].reshape(-1) - 25.0 for k in range(n)])
    out, x, pixels = quiet._render_words(img, 0)
    step = mc.quantisation_step(quiet.params, out, x, pixels)
    var = errs[:, pixels].var(axis=0)
    expected = 3.0 ** 2 + step ** 2 / 12
    # pooled over 384 pixels x 400 frames: the relative sampling error of the mean variance ~0.4 %
    assert np.mean(var) / np.mean(expected) == pytest.approx(1.0, abs=0.03)
    # the noise is in counts, To ~ (counts)^(1/4): second-order bias -1.5 var / T_K (Jensen)
    e = errs[:, pixels]
    bias = -1.5 * np.mean(expected) / 298.15                     # -0.046 degC
    assert abs(e.mean() - bias) < 5 * np.sqrt(np.mean(expected) / e.size), (e.mean(), bias)
    # reproducible per (seed, tick), fresh per tick
    a, b = cam.frame(img, 7)[0], cam.frame(img, 7)[0]
    assert np.array_equal(a, b) and not np.array_equal(a, cam.frame(img, 8)[0])
    with pytest.raises(mlx.Mlx90640Error, match="needs an rng"):
        cam.render(img)


def test_bad_config_and_images_are_errors():
    for kw, match in [({"pattern": "zigzag"}, "pattern"), ({"emissivity": 0.0}, "emissivity"),
                      ({"conversion_emissivity": 1.5}, "conversion_emissivity"), ({"netd": -1.0}, "netd"),
                      ({"vdd": 5.0}, "vdd"), ({"ta": float("nan")}, "ta")]:
        with pytest.raises(mlx.Mlx90640Error, match=match):
            mc.AdcCameraConfig(**kw)
    cam = mc.AdcCamera(mc.AdcCameraConfig(netd=0.0))
    with pytest.raises(mlx.Mlx90640Error, match="expected 24x32"):
        cam.render(np.zeros((24, 31)))
    with pytest.raises(mlx.Mlx90640Error, match="finite"):
        cam.render(np.full((24, 32), np.nan))


def _nominal_fields(iterations=200, dt=0.25):
    """The nominal closed loop (grid simulator, today's camera with noise off): the field of
    every tick and today's frame of it."""
    plant = HeatBedPlant()
    cam = ThermalCamera(CameraConfig(noise="none"), plant.n)
    roi = specimen_roi_mask()
    cfg, s = PidConfig(dt=dt), PidState()
    frames = []
    for _ in range(iterations):
        img = cam.true_image(plant.field)
        frames.append(img)
        p, _, s = pid_step(cfg, s, float(img[roi].mean()))
        plant.step(float(p), dt)
    return frames


def test_adc_camera_on_the_nominal_loop_agrees_with_today_s_camera_within_the_step():
    frames = _nominal_fields()
    adc = mc.AdcCamera(mc.AdcCameraConfig(netd=0.0, image_rate_hz=4.0))
    for k in list(range(0, 200, 9)) + [199]:
        _check_round_trip(adc, frames[k])
    # the ROI mean the controller would compute differs by less than the largest half step
    roi = specimen_roi_mask()
    conv = adc.convert(adc.render(frames[199]))
    assert abs(conv[roi].mean() - frames[199][roi].mean()) < 0.5 * 0.3   # step at ~170 degC: < 0.3


# ---------------------------------------------------------------------------------------------
# the camera node (in-process, one node)
# ---------------------------------------------------------------------------------------------

def _spin_camera(overrides, field, stamp_ns):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from helpers import spin_until
    from sls_graph.image import image_from_array
    from sls_graph.node import create_publisher, create_subscription
    from sls_graph.topics import EEPROM_TOPIC, FIELD_TOPIC, IMAGE_TOPIC, RAW_TOPIC
    from sls_thermal_plant.camera_node import ThermalCameraNode
    import rclpy

    cam = ThermalCameraNode(parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    probe = rclpy.create_node("adc_probe")
    got = {IMAGE_TOPIC: [], RAW_TOPIC: [], EEPROM_TOPIC: []}
    for t in got:
        create_subscription(probe, t, got[t].append, True)
    pub = create_publisher(probe, FIELD_TOPIC, True)
    ex = SingleThreadedExecutor()
    ex.add_node(cam)
    ex.add_node(probe)
    try:
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0 and
                          (got[EEPROM_TOPIC] or not overrides.get("adc_level")), 20)
        pub.publish(image_from_array(np.flipud(field), stamp_ns, "field"))   # the node flips it back
        assert spin_until(ex, lambda: got[IMAGE_TOPIC], 20)
        ex.spin_once(timeout_sec=0.2)
    finally:
        ex.remove_node(cam)
        ex.remove_node(probe)
        cam.destroy_node()
        probe.destroy_node()
    return got


def _words(msg):
    assert msg.encoding == "mono16" and msg.is_bigendian == 0 and msg.step == 2 * msg.width
    return np.frombuffer(bytes(msg.data), dtype="<u2").reshape(msg.height, msg.width).astype(np.int64)


def test_camera_node_publishes_raw_frames_their_conversion_and_the_eeprom(ros_context):
    from sls_graph.image import decode_image
    from sls_graph.stamps import stamp_to_ns
    from sls_graph.topics import EEPROM_TOPIC, IMAGE_TOPIC, RAW_TOPIC

    plant = HeatBedPlant()
    for _ in range(40):
        plant.step(1.5, 0.25)
    field = plant.field.copy()
    ns = 3 * 250_000_000                                         # tick 3 at 4 Hz
    got = _spin_camera({"noise": "none", "adc_level": True, "adc_netd": 0.0, "adc_ta": 28.0}, field, ns)
    (ee,), (raw,), (img,) = got[EEPROM_TOPIC], got[RAW_TOPIC], got[IMAGE_TOPIC]
    assert np.array_equal(_words(ee)[0], mlx.load_eeprom()) and ee.width == 832
    assert (raw.height, raw.width) == (2, 834) and stamp_to_ns(raw.header.stamp) == ns
    assert raw.header.frame_id == img.header.frame_id == "mlx90640_optical_frame"
    frames = _words(raw)
    assert [int(f[833]) for f in frames] == [0, 1] and (int(frames[0][832]) >> 7) & 7 == 4   # device at 8 Hz
    # the raw frames are the pure model's of the true image; the image is their conversion
    # (the field travels as float32, and today's camera's frame is float32)
    truth = ThermalCamera(CameraConfig(noise="none"), plant.n).frame(field.astype(np.float32).astype(float), 3)
    adc = mc.AdcCamera(mc.AdcCameraConfig(netd=0.0, ta=28.0, vdd=3.3))    # adc_vdd's default
    assert np.array_equal(frames, adc.render(truth))
    conv = decode_image(img)
    assert np.array_equal(conv, adc.convert(frames).astype(np.float32).astype(float))
    assert np.max(np.abs(conv - truth)) < 0.6                    # within half a count (~1 degC at 25)


def test_camera_node_without_adc_level_publishes_no_raw_frames(ros_context, tmp_path):
    from sls_graph.params import StartupError
    from sls_graph.topics import EEPROM_TOPIC, RAW_TOPIC
    from sls_thermal_plant.camera_node import ThermalCameraNode
    from rclpy.parameter import Parameter

    field = np.full((HeatBedPlant().n,) * 2, 25.0)
    ee = mlx.load_eeprom().copy()
    ee[100] ^= 0x0400                                            # any valid change of a pixel word
    path = tmp_path / "ee.csv"
    path.write_text(",".join(str(w) for w in ee))
    got = _spin_camera({"noise": "none", "eeprom_file": str(path)}, field, 0)
    assert got[RAW_TOPIC] == [] and got[EEPROM_TOPIC] == []      # the default graph is unchanged
    got = _spin_camera({"noise": "none", "eeprom_file": str(path), "adc_level": True}, field, 0)
    assert np.array_equal(_words(got[EEPROM_TOPIC][0])[0], ee) and len(got[RAW_TOPIC]) == 1
    ee[0x33] = 0x008A                                            # kVdd = 0
    path.write_text(",".join(str(w) for w in ee))
    with pytest.raises(StartupError, match=r"'eeprom_file'.*0x2433.*kVdd = 0"):
        ThermalCameraNode(parameter_overrides=[Parameter("eeprom_file", value=str(path))])
    with pytest.raises(StartupError, match=r"'adc_pattern'"):
        ThermalCameraNode(parameter_overrides=[Parameter("adc_level", value=True),
                                               Parameter("adc_pattern", value="zigzag")])
    with pytest.raises(StartupError, match=r"ADC level .*control_rate_hz 64"):
        ThermalCameraNode(parameter_overrides=[Parameter("adc_level", value=True),
                                               Parameter("control_rate_hz", value=64.0)])


def test_the_recorder_records_raw_frames_and_the_eeprom(ros_context, tmp_path):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from helpers import spin_until
    from sls_graph.image import image_from_array
    from sls_graph.node import create_publisher
    from sls_graph.topics import EEPROM_TOPIC, FIELD_TOPIC, RAW_TOPIC
    from sls_thermal_plant.camera_node import ThermalCameraNode
    from sls_uq_monitor import bag as bags
    from sls_uq_monitor.recorder import make_recorder_node

    bag = tmp_path / "bag"
    recorder = make_recorder_node(cli_args=["--ros-args", "-p", f"bag:={bag}"])
    cam = ThermalCameraNode(parameter_overrides=[Parameter("noise", value="none"), Parameter("adc_level", value=True),
                                                 Parameter("adc_netd", value=0.0)])
    probe = rclpy.create_node("adc_field")
    pub = create_publisher(probe, FIELD_TOPIC, True)
    ex = SingleThreadedExecutor()
    nodes = [recorder, cam, probe]
    for n in nodes:
        ex.add_node(n)
    n = HeatBedPlant().n
    fields = [np.full((n, n), 30.0), np.full((n, n), 30.0) + np.linspace(0, 150, n)]
    try:
        assert spin_until(ex, lambda: pub.get_subscription_count() >= 2, 20)   # camera + recorder
        for k, f in enumerate(fields):
            pub.publish(image_from_array(np.flipud(f), k * 250_000_000, "field"))
        assert spin_until(ex, lambda: recorder.counts().get(RAW_TOPIC, 0) >= 2 and
                          recorder.counts().get(EEPROM_TOPIC, 0) >= 1, 30)
        recorder.close()
    finally:
        for nd in nodes:
            ex.remove_node(nd)
            nd.destroy_node()
    raw = [bags.deserialize(m.data, m.msgtype) for m in bags.iter_raw(bag, [RAW_TOPIC])]
    ee = [bags.deserialize(m.data, m.msgtype) for m in bags.iter_raw(bag, [EEPROM_TOPIC])]
    assert len(raw) == 2 and len(ee) == 1
    assert np.array_equal(_words(ee[0])[0], mlx.load_eeprom())
    adc = mc.AdcCamera(mc.AdcCameraConfig(netd=0.0, ta=25.0, vdd=3.3))
    today = ThermalCamera(CameraConfig(noise="none"), n)
    for k, (msg, f) in enumerate(zip(raw, fields, strict=True)):
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == k * 250_000_000
        assert np.array_equal(_words(msg), adc.render(today.frame(f.astype(np.float32).astype(float), k)))


def _closed_loop(camera_overrides, iterations=200):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Temperature

    from helpers import GAUSSIAN_YAML, spin_until
    from sls_graph.qos import command_qos
    from sls_pid_controller.controller_node import PidControllerNode
    from sls_thermal_plant.camera_node import ThermalCameraNode
    from sls_thermal_plant.plant_node import ThermalPlantNode

    args = ["--ros-args", "--params-file", str(GAUSSIAN_YAML)]
    shared = [Parameter("iterations", value=iterations)]
    plant = ThermalPlantNode(cli_args=args, parameter_overrides=shared + [
        Parameter("start_delay", value=0.0),
        Parameter("wait_for_subscribers", value=["/sls/plant/temperature_field:1", "/sls/camera/image:1",
                                                 "/sls/laser/power:1"])])
    camera = ThermalCameraNode(cli_args=args, parameter_overrides=shared + [
        Parameter(k, value=v) for k, v in camera_overrides.items()])
    controller = PidControllerNode(cli_args=args, parameter_overrides=shared)
    probe = Node("adc_loop_probe")
    measured = []
    probe.create_subscription(Temperature, "/sls/controller/measured_temperature",
                              lambda m: measured.append(m.temperature), command_qos())
    ex = SingleThreadedExecutor()
    nodes = [plant, camera, controller, probe]
    for n in nodes:
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: plant.finished and len(measured) >= iterations, 180)
    finally:
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()
    return np.array(measured[:iterations])


def test_the_live_loop_runs_on_the_adc_level_camera(ros_context):
    # plant + camera + controller in one process, 200 lockstep ticks, noise off: the controller
    # accepts every converted frame, and its measurements (ROI means) follow today's camera's
    # nominal loop within the rounding: the ROI mean of 108 pixel rounding errors, each ~U(+-step/2)
    # with a step <= 1.2 degC, has std <= 1.2 / sqrt(12 * 108) = 0.033 degC; 3 std = 0.1
    # (measured: 0.011 at tick 0, at most 0.023 over the run)
    today = _closed_loop({"noise": "none"})
    adc = _closed_loop({"noise": "none", "adc_level": True, "adc_netd": 0.0})
    assert len(adc) == len(today) == 200 and np.all(np.isfinite(adc))
    d = np.abs(adc - today)
    assert np.max(d) < 0.1, (d[0], np.max(d))
    assert np.max(d) > 0                                            # (the words are rounded)


def test_render_subpage_is_the_camera_s_frame(params):
    img = np.linspace(10.0, 250.0, 768).reshape(24, 32)
    cam = mc.AdcCamera(mc.AdcCameraConfig(netd=0.0, ta=27.0, vdd=3.3, emissivity=0.9, tr=12.0,
                                          conversion_emissivity=0.9, conversion_tr=12.0))
    raw = cam.render(img)
    for s in (0, 1):
        f, x, pixels = mc.render_subpage(params, img, s, ta=27.0, vdd=3.3, emissivity=0.9, tr=12.0,
                                         refresh_rate_hz=8.0)
        assert np.array_equal(f, raw[s])
        conv = mlx.object_temperatures(params, f, 0.9, 12.0)
        assert np.all(np.abs(conv[pixels] - img.reshape(-1)[pixels]) <= 0.6)
        g, _, _ = mc.render_subpage(params, img, s, ta=27.0, vdd=3.3, emissivity=0.9, tr=12.0,
                                    refresh_rate_hz=8.0, noise_counts=2.0, rng=np.random.default_rng(1))
        d = g[pixels].astype(np.int64) - f[pixels]
        d = np.where(d > 32767, d - 65536, np.where(d < -32767, d + 65536, d))
        assert 1.8 < d.std() < 2.3               # sqrt(4 + <= 1/6) counts; std error ~0.07 (384 pixels)
    with pytest.raises(mlx.Mlx90640Error, match="needs an rng"):
        mc.render_subpage(params, img, 0, noise_counts=1.0)
    with pytest.raises(mlx.Mlx90640Error, match="subpage must be 0 or 1"):
        mc.render_subpage(params, img, 2)
