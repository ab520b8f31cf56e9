# A lab rig: two CiA 402 stepper drives (Nanotec, Trinamic, maxon, ...) on SocketCAN.
# Bring the interface up first, e.g.:  sudo ip link set can0 up type can bitrate 1000000
# Check the drives answer:  candump can0  (heartbeats 0x701, 0x702 after power-up).
# Joint zero is the drives' position 0: home the fingers (both straight, θ = 0) before a run.
kind: lab
can:
  interface: socketcan        # or pcan, kvaser, ixxat, ... (python-can interface names)
  channel: can0
  bitrate: 1000000
hand:
  backend: canopen
  nodes: {right: 1, left: 2}
  steps_per_rev: 200
  microsteps: 16              # as set on the drive (or its 0x2000-range object)
  gear_ratio: 50.0            # check your gearbox: motor revolutions per finger revolution
  direction: {right: 1, left: -1}   # flip a finger whose motor is mounted mirrored
  limits_deg: {right: [-25.0, 35.0], left: [-25.0, 35.0]}
  profile_velocity_deg_s: 10.0
  profile_acceleration_deg_s2: 100.0
  quick_stop_deceleration_deg_s2: 1000.0
  move_timeout_s: 5.0
  state_timeout_s: 1.0
  sdo_timeout_s: 0.5
  heartbeat_period_ms: 100
  heartbeat_timeout_factor: 3.0
camera:
  backend: opencv
  device: 0                   # cv2.VideoCapture index or a stream URL
  width_px: 640
  height_px: 480
  exposure: null              # null: the camera's automatic exposure
  frame_every_steps: 1
  grab_retries: 3
  calibration_frame: ask      # prompts to lay the checkerboard before the run
marker: {width_mm: 40.0, height_mm: 20.0}   # the black paper on the object
calibration:
  board_cols: 9
  board_rows: 7
  square_mm: 8.0
  distortion: true
