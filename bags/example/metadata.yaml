rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    git_commit: de444469d2fb09fa8b5e9229a5771bae138a1087
    param.control_rate_hz: '4.0'
    param.iterations: '200'
    param.lockstep: 'True'
    param.scenario: paper-gaussian
    param.scenario_version: '1'
    recorded_at_utc: '2026-12-15T11:41:19Z'
    scenario: paper-gaussian
    scenario_file: /tmp/sls-uq-run-wb78gjqv/paper-gaussian.yaml
    scenario_version: '1'
    scenario_yaml: "/**:\n  ros__parameters:\n    scenario: paper-gaussian\n    scenario_version:
      1\n    control_rate_hz: 4.0\n    lockstep: true\n    iterations: 200\nthermal_plant:\n\
      \  ros__parameters:\n    use_sim_time: false\n    density: 450.0\n    heat_capacity:
      2200.0\n    conductivity: 0.1\n    absorptivity: 0.49\n    beam_radius: 0.00015\n\
      \    penetration_depth: 0.0002\n    layer_depth: 0.001\n    h_top: 20.0\n  \
      \  h_cake: 145.0\n    heater_temperature: 164.25\n    initial_temperature: 165.0\n\
      \    hatch_mm: 0.175\n    scan_speed_mm_s: 450.0\n    cell_mm: 1.0\n    substeps:
      10\n    laser_p_max: 2.3\n    wait_for_subscribers:\n    - /sls/plant/temperature_field:2\n\
      \    - /sls/camera/image:3\n    - /sls/laser/power:4\n    monitor_max_lag: 8\n\
      thermal_camera:\n  ros__parameters:\n    use_sim_time: true\n    noise: gaussian\n\
      \    noise_parameters:\n    - 0.5\n    pixel_noise_std: 0.0\n    quantization:
      0.0\n    seed: 1\npid_controller:\n  ros__parameters:\n    use_sim_time: true\n\
      \    kp: 0.1\n    ki: 0.05\n    kd: 5.0e-05\n    setpoint: 167.5\n    p_min:
      0.0\n    p_max: 2.3\n    safe_power: 0.0\n    frame_timeout: 2.0\nuq_monitor:\n\
      \  ros__parameters:\n    use_sim_time: true\nrecorder:\n  ros__parameters:\n\
      \    use_sim_time: true\n    topics:\n    - /clock\n    - /diagnostics\n   \
      \ - /sls/**\n"
    sls_uq_bag_format: '1'
    software_version: 0.1.0
  duration:
    nanoseconds: 2933448288
  files:
  - duration:
      nanoseconds: 2933448288
    message_count: 1836
    path: example.mcap
    starting_time:
      nanoseconds_since_epoch: 1797334883412668700
  message_count: 1836
  relative_file_paths:
  - example.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1797334883412668700
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 200
    topic_metadata:
      name: /clock
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: rosgraph_msgs/msg/Clock
      type_description_hash: 
        RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564
  - message_count: 36
    topic_metadata:
      name: /diagnostics
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: diagnostic_msgs/msg/DiagnosticArray
      type_description_hash: 
        RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e
  - message_count: 200
    topic_metadata:
      name: /sls/controller/measured_temperature
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/Temperature
      type_description_hash: 
        RIHS01_72514a14126ab9f8a9abec974c78e5610a367b59db5da355ff1fb982d5bad4b8
  - message_count: 200
    topic_metadata:
      name: /sls/laser/power
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 200
    topic_metadata:
      name: /sls/camera/image
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/Image
      type_description_hash: 
        RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
  - message_count: 200
    topic_metadata:
      name: /sls/plant/roi_temperature
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/Temperature
      type_description_hash: 
        RIHS01_72514a14126ab9f8a9abec974c78e5610a367b59db5da355ff1fb982d5bad4b8
  - message_count: 200
    topic_metadata:
      name: /sls/plant/temperature_field
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/Image
      type_description_hash: 
        RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
  - message_count: 200
    topic_metadata:
      name: /sls/uq/error
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/Float64MultiArray
      type_description_hash: 
        RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
  - message_count: 200
    topic_metadata:
      name: /sls/uq/power
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/Float64MultiArray
      type_description_hash: 
        RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
  - message_count: 200
    topic_metadata:
      name: /sls/uq/status
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/Float64MultiArray
      type_description_hash: 
        RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
  version: 9
