# Scenario "paper-gaussian": the paper's closed loop with Gaussian measurement uncertainty
# eps_t ~ N(0, 0.5^2) degC (paper, sec. 2 and appendix). One file configures every node of the
# graph (ROS 2 parameter file: `--ros-args --params-file paper_gaussian.yaml`) and the offline
# analysis (`sls_uq_monitor.analysis.load_scenario`). Units: SI unless a name says otherwise.
/**:
  ros__parameters:
    scenario: paper-gaussian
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
    noise: gaussian             # none | gaussian | uniform | any scipy.stats continuous distribution
    noise_parameters: [0.5]     # gaussian: [sigma]; uniform: [half_width]; scipy: [shapes..., loc, scale]
    pixel_noise_std: 0.0        # degC, per-pixel noise (the MLX90640's NETD is ~0.1 K at 1 Hz)
    quantization: 0.0           # degC, 0 = no rounding
    seed: 1

pid_controller:
  ros__parameters:
    use_sim_time: true
    kp: 0.1                     # W/degC
    ki: 0.05                    # W/(degC s)
    kd: 0.00005                 # W s/degC
    setpoint: 167.5             # degC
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
