# A cell whose arm is fronted by a PLC speaking Modbus TCP through a site register map.
# Against the simulator: cellctl sim modbus-robot --map config/examples/hans_plc_map.yaml --port 1502
cell:
  id: plc1

robot:
  type: modbus
  host: 192.168.0.20
  port: 502
  device_id: 1
  register_map: hans_plc_map.yaml   # relative to this file
  timeout: 1.0
  poll_period: 0.02
  limits: {max_speed_l: 0.5, max_accel_l: 1.5, max_speed_j: 1.0, max_accel_j: 2.0}

gripper:
  type: robotiq_rtu
  port: socket://192.168.0.21:4001
  device_id: 9

workspace:
  min: [-0.8, -0.8, 0.0]
  max: [0.8, 0.8, 1.0]
  tool_cone_deg: 45.0
