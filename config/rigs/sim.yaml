# The simulated rig: emulated CiA 402 drives on a python-can virtual bus.
# The same keys as lab.yaml; the `sim` section only exists here.
kind: sim
can:
  interface: virtual          # python-can interface
  channel: lmee-sim           # virtual bus name (in-process)
  bitrate: 1000000
hand:
  backend: canopen
  nodes: {right: 1, left: 2}  # CANopen node ids
  steps_per_rev: 200          # full steps per motor revolution
  microsteps: 16
  gear_ratio: 50.0            # motor revolutions per joint revolution
  direction: {right: 1, left: 1}
  limits_deg: {right: [-25.0, 35.0], left: [-25.0, 35.0]}
  profile_velocity_deg_s: 20.0
  profile_acceleration_deg_s2: 400.0
  quick_stop_deceleration_deg_s2: 2000.0
  move_timeout_s: 5.0
  state_timeout_s: 1.0
  sdo_timeout_s: 0.3
  heartbeat_period_ms: 100
  heartbeat_timeout_factor: 3.0
sim:
  speed: 20.0                 # emulator clock, times real time
