# Register map: a Han's Elfin arm fronted by a PLC that exposes it as a Modbus TCP slave.
# Han's publishes no Modbus slave map of its own; this is the map a site's PLC program implements
# (cellctl sim modbus-robot --map config/examples/hans_plc_map.yaml serves exactly this).
# Units: each register's value in `unit` is raw * scale; cellctl converts to metres / radians.
description: Han's Elfin E05 behind a PLC (example site map)
byte_order: big          # byte order inside each 16-bit word
word_order: big          # 32-bit values: high word first (ABCD)
status_table: holding    # status read with FC03 (input: FC04)

registers:
  # ---- status (PLC -> cellctl)
  status_word:    {address: 0,  type: uint16, access: read}
  error_code:     {address: 1,  type: uint16, access: read}
  heartbeat_echo: {address: 2,  type: uint16, access: read}
  act_x:  {address: 10, type: float32, unit: mm,  access: read}
  act_y:  {address: 12, type: float32, unit: mm,  access: read}
  act_z:  {address: 14, type: float32, unit: mm,  access: read}
  act_rx: {address: 16, type: float32, unit: deg, access: read}
  act_ry: {address: 18, type: float32, unit: deg, access: read}
  act_rz: {address: 20, type: float32, unit: deg, access: read}
  act_j1: {address: 22, type: int32, scale: 0.001, unit: deg, access: read}
  act_j2: {address: 24, type: int32, scale: 0.001, unit: deg, access: read}
  act_j3: {address: 26, type: int32, scale: 0.001, unit: deg, access: read}
  act_j4: {address: 28, type: int32, scale: 0.001, unit: deg, access: read}
  act_j5: {address: 30, type: int32, scale: 0.001, unit: deg, access: read}
  act_j6: {address: 32, type: int32, scale: 0.001, unit: deg, access: read}
  # ---- commands (cellctl -> PLC)
  command:     {address: 100, type: uint16, access: write}
  heartbeat:   {address: 101, type: uint16, access: write}
  move_type:   {address: 102, type: uint16, access: write}
  speed_l:     {address: 103, type: uint16, unit: mm/s, access: write}
  accel_l:     {address: 104, type: uint16, unit: mm/s2, access: write}
  speed_j:     {address: 105, type: uint16, scale: 0.1, unit: deg/s, access: write}
  accel_j:     {address: 106, type: uint16, scale: 0.1, unit: deg/s2, access: write}
  tgt_x:  {address: 110, type: float32, unit: mm,  access: write}
  tgt_y:  {address: 112, type: float32, unit: mm,  access: write}
  tgt_z:  {address: 114, type: float32, unit: mm,  access: write}
  tgt_rx: {address: 116, type: float32, unit: deg, access: write}
  tgt_ry: {address: 118, type: float32, unit: deg, access: write}
  tgt_rz: {address: 120, type: float32, unit: deg, access: write}
  tgt_j1: {address: 122, type: int32, scale: 0.001, unit: deg, access: write}
  tgt_j2: {address: 124, type: int32, scale: 0.001, unit: deg, access: write}
  tgt_j3: {address: 126, type: int32, scale: 0.001, unit: deg, access: write}
  tgt_j4: {address: 128, type: int32, scale: 0.001, unit: deg, access: write}
  tgt_j5: {address: 130, type: int32, scale: 0.001, unit: deg, access: write}
  tgt_j6: {address: 132, type: int32, scale: 0.001, unit: deg, access: write}

flags:                   # bits of status registers
  ready:     {register: status_word, bit: 0}   # enabled, no error: motion allowed
  busy:      {register: status_word, bit: 1}
  done:      {register: status_word, bit: 2}
  error:     {register: status_word, bit: 3}
  estop:     {register: status_word, bit: 4}
  safeguard: {register: status_word, bit: 5}

pose:
  rotation: euler_xyz    # Han's convention: fixed-axis XYZ, R = Rz Ry Rx
  actual: [act_x, act_y, act_z, act_rx, act_ry, act_rz]
  target: [tgt_x, tgt_y, tgt_z, tgt_rx, tgt_ry, tgt_rz]

joints:
  actual: [act_j1, act_j2, act_j3, act_j4, act_j5, act_j6]
  target: [tgt_j1, tgt_j2, tgt_j3, tgt_j4, tgt_j5, tgt_j6]

move:
  type_register: move_type
  linear: 1
  joint: 2
  speed_linear: speed_l
  accel_linear: accel_l
  speed_joint: speed_j
  accel_joint: accel_j

commands:
  register: command
  idle: 0
  start: 1
  stop: 2
  reset: 3
  enable: 4

handshake:
  ack_timeout: 1.0       # s for busy to rise after start
  done_timeout: 120.0    # s a motion may take
  error_code: error_code

heartbeat:
  register: heartbeat
  echo: heartbeat_echo
  period: 0.2            # s between increments
  timeout: 1.0           # the PLC stops the arm after this long without a change
  lost_error_code: 901

kinematics:              # Elfin-like 6R, standard DH; used to check joint targets against the workspace
  dh_a: [0.0, -0.40, -0.38, 0.0, 0.0, 0.0]
  dh_alpha_deg: [90.0, 0.0, 0.0, 90.0, -90.0, 0.0]
  dh_d: [0.20, 0.0, 0.0, 0.13, 0.11, 0.10]

joint_limits_deg: [[-360, 360], [-360, 360], [-160, 160], [-360, 360], [-360, 360], [-360, 360]]
