# The simulated cell: every device runs on loopback and speaks its real protocol.
# This file is the embedded default (cellctl uses it when no --config is given).
cell:
  id: sim1

bus:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  connect: []
  status_period: 0.5

journal:
  path: var/journal.sqlite

cameras:
  overhead:
    type: blaze_aravis
    serial: SIMBLAZE01
    address: 127.0.0.1
    components: [range, intensity, confidence]
    timeout: 5.0

robot:
  type: ur_rtde
  host: 127.0.0.1
  model: ur10
  tcp_offset: [0.0, 0.0, 0.10, 0.0, 0.0, 0.0]   # suction cup tip 100 mm from the flange
  payload_kg: 1.0
  limits: {max_speed_l: 1.0, max_accel_l: 2.0, max_speed_j: 1.5, max_accel_j: 3.0}

gripper:
  type: ur_tool_io
  output: 0
  vacuum_sensor_input: 0     # vacuum-ok switch on tool input 0
  settle_time: 0.3

calibration:
  - camera: overhead
    mode: eye-to-hand
    # The simulated camera is mounted at a known pose; a real cell names a calibration file.
    fixed_T_base_camera:
      - [0.0, -1.0, 0.0, 0.75]
      - [-1.0, 0.0, 0.0, 0.0]
      - [0.0, 0.0, -1.0, 1.6]
      - [0.0, 0.0, 0.0, 1.0]

workspace:
  min: [-1.3, -1.3, -0.45]
  max: [1.3, 1.3, 1.2]
  tool_cone_deg: 45.0        # tool z must point within 45 deg of straight down
  cone_axis: [0.0, 0.0, -1.0]

tasks:
  depalletize:
    drop_pose: [0.0, -0.85, 0.15, 3.14159265, 0.0, 0.0]
    approach_height: 0.12
    lift_height: 0.25
    speed: 1.0
    accel: 2.0
    approach_speed: 0.25
    pallet_roi_min: [0.25, -0.70, -0.40]   # the pallet's place: boxes elsewhere (placed ones) are ignored
    pallet_roi_max: [1.25, 0.70, 1.20]
    home_joints: [3.1416, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]   # tool down above the pallet

sim:
  enabled: true
  world:
    floor_z: -0.5
    pallet_center: [0.75, 0.0]
    pallet_size: [0.8, 1.2, 0.144]
    boxes: {size: [0.40, 0.30, 0.25], grid: [2, 2], layers: 2, gap: 0.005}
    grasp_tolerance_mm: 20.0
    grasp_tolerance_deg: 8.0
  ur: {host: 127.0.0.1, model: ur10}
  camera:
    host: 127.0.0.1
    serial: SIMBLAZE01
    width: 640
    height: 480
    fx: 520.0
    fy: 520.0
    cx: 319.5
    cy: 239.5
    T_base_camera:
      - [0.0, -1.0, 0.0, 0.75]
      - [-1.0, 0.0, 0.0, 0.0]
      - [0.0, 0.0, -1.0, 1.6]
      - [0.0, 0.0, 0.0, 1.0]
    noise: true
