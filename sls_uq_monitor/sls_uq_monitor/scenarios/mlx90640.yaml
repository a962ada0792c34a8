# Scenario "mlx90640": the paper's closed loop measured through the MLX90640 itself (`noise: mlx90640`,
# sls_thermal_plant.mlx90640_noise). The camera renders the plant's field at the ADC level with the
# scene's TRUE emissivity and reflected temperature, drawn ONCE per run (seeded by the camera's seed)
# from the ranges below, adds the pixel noise of the device's NETD, rounds every word, and converts
# with the NOMINAL emissivity / reflected temperature; the monitor's twin propagates those four
# sources (emissivity and reflected temperature per run, pixel noise and rounding per tick).
#
# Operating point: the laser's authority is P in [0, 2.3] W, i.e. a true ROI temperature in
# [164.25, 167.89] degC (heaters 164.25 degC, gain 1.58 degC/W). The emissivity range maps to a
# systematic measurement offset of ~98.7 degC per unit eps at 166 degC, so U[0.94, 0.96] is +-1 degC:
# with the setpoint at 166.0 degC (mid-authority) the PID can hold every run's offset without
# saturating. The paper's 167.5 degC leaves 0.4 degC of headroom, and U[0.93, 0.97] (+-2 degC) is
# wider than the whole authority: such runs saturate the laser.
#
# The monitor reports what this assumed emissivity knowledge costs: the laser power's 95 % interval
# grows to ~1.24 W at steady state, beyond uq_monitor's default power_interval_error (1 W), so its
# /diagnostics "laser power" goes WARN after ~40 ticks and ERROR after ~55 -- by design of the limits.
# Its innovation-based noise check assumes i.i.d. innovations; a per-run offset breaks that (see
# README, noise: mlx90640) and it may WARN "measurement noise inconsistent".
/**:
  ros__parameters:
    scenario: mlx90640
    scenario_version: 1
    control_rate_hz: 4.0        # camera refresh = control rate; one of the MLX90640 rates (Hz)
    lockstep: true              # plant advances only after the controller answered the frame
    iterations: 200             # control ticks of one run (the paper's 200 iterations)

thermal_plant:
  ros__parameters:
    use_sim_time: false         # the plant owns simulated time and publishes /clock
    density: 450.0              # kg/m^3
    heat_capacity: 2200.0       # J/(kg K)
    conductivity: 0.1           # W/(m K)
    absorptivity: 0.49
    beam_radius: 0.00015        # m
    penetration_depth: 0.0002   # m
    layer_depth: 0.001          # m
    h_top: 20.0                 # W/(m^2 K)
    h_cake: 145.0               # W/(m^2 K)
    heater_temperature: 164.25  # degC
    initial_temperature: 165.0  # degC
    hatch_mm: 0.175
    scan_speed_mm_s: 450.0
    cell_mm: 1.0
    substeps: 10
    laser_p_max: 2.3            # W

thermal_camera:
  ros__parameters:
    use_sim_time: true
    noise: mlx90640             # the ADC-level device is the noise (parameters below and adc_*)
    noise_parameters: []        # none with mlx90640
    mlx_emissivity_range: [0.94, 0.96]   # the scene's true emissivity ~ U[low, high], drawn once per run
    adc_conversion_emissivity: 0.95      # the emissivity the conversion assumes (nominal)
    mlx_reflected_temperature: -300.0    # degC the conversion assumes; < -273.15 = Ta - 8 (17.04 degC here)
    mlx_reflected_half_width: 5.0        # degC: the true reflected temperature ~ U[Tr - 5, Tr + 5] per run
    adc_ta: 25.0                # degC, the sensor's ambient temperature
    adc_vdd: 3.3                # V
    adc_pattern: chess
    adc_netd: -1.0              # -1 = datasheet NETD at the device's rate (2 x 4 Hz: 0.28 K rms at 25 degC)
    pixel_noise_std: 0.0        # no degC-level noise on top of the device's
    quantization: 0.0
    seed: 1

pid_controller:
  ros__parameters:
    use_sim_time: true
    kp: 0.1                     # W/degC
    ki: 0.05                    # W/(degC s)
    kd: 0.00005                 # W s/degC
    setpoint: 166.0             # degC (mid-authority, see the header)
    p_min: 0.0                  # W
    p_max: 2.3                  # W
    safe_power: 0.0             # W, commanded while frames are bad or missing
    frame_timeout: 2.0          # s (wall clock), no frame for this long -> safe power

uq_monitor:
  ros__parameters:
    use_sim_time: true

recorder:
  ros__parameters:
    use_sim_time: true
