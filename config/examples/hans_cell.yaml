# A cell with a Han's Elfin arm (TCP 10003 command protocol), a Robotiq 2F-85 on RS-485 and a
# blaze ToF camera. For a dual-arm S30 box, run one cell per arm with robot_id 0 and 1.
# Against the simulators: cellctl sim hans --port 10003 and
# cellctl sim robotiq --listen 127.0.0.1:5020 (then port: socket://127.0.0.1:5020).
cell:
  id: hans1

bus:
  mode: peer
  listen: ["tcp/127.0.0.1:7448"]

journal:
  path: var/hans1-journal.sqlite

cameras:
  overhead:
    type: blaze_aravis
    serial: "24000001"
    components: [range, intensity, confidence]
    timeout: 5.0

robot:
  type: hans
  host: 192.168.0.10          # the control box
  port: 10003
  robot_id: 0                 # 1 = second arm of an S30 box
  tcp_name: TCP               # TCP and UCS as named on the teach pendant
  ucs_name: Base
  connect_timeout: 5.0
  reply_timeout: 2.0
  enable_timeout: 15.0
  move_timeout: 120.0
  blend_radius_mm: 0.0
  poll_period: 0.02
  limits: {max_speed_l: 0.5, max_accel_l: 1.5, max_speed_j: 1.0, max_accel_j: 2.0}

gripper:
  type: robotiq_rtu
  port: /dev/ttyUSB0          # or socket://HOST:PORT through a serial-to-Ethernet bridge
  baudrate: 115200
  device_id: 9
  speed: 200                  # 0..255
  force: 120                  # 0..255 (grip(force=N) takes newtons)
  activation_timeout: 10.0
  timeout: 5.0

calibration:
  - camera: overhead
    mode: eye-to-hand
    fixed_T_base_camera:
      - [0.0, -1.0, 0.0, 0.60]
      - [-1.0, 0.0, 0.0, 0.0]
      - [0.0, 0.0, -1.0, 1.50]
      - [0.0, 0.0, 0.0, 1.0]

workspace:
  min: [-0.8, -0.8, 0.0]
  max: [0.8, 0.8, 1.0]
  tool_cone_deg: 45.0
  cone_axis: [0.0, 0.0, -1.0]
