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
  sdo_timeout_s: 1.0        # the emulated drives answer in the same process: a loaded PC (a test suite on both cores) held them 0.3 s
  heartbeat_period_ms: 100
  heartbeat_timeout_factor: 8.0   # the emulated drives run in this process: a loaded PC (the test suite's heaviest
                                  # tests together on two cores) starved their heartbeats 482 ms; a real drive's not
camera:
  backend: sim
  width_px: 640
  height_px: 480
  frame_every_steps: 1        # a frame after every basic motion
  calibration_frame: auto     # the simulated camera renders a checkerboard before the run
calibration:                  # the checkerboard (inner corners) and lens model fitted from it
  board_cols: 9               # (the simulated camera renders this board)
  board_rows: 7
  square_mm: 8.0
  distortion: true
marker: {width_mm: 40.0, height_mm: 20.0}   # the black paper on the object (rendered on the sim rig)
sim:
  speed: 20.0                 # emulator clock, times real time
  seed: 0                     # seeds the camera noise and the bad frames
  bad_frame_rate: 0.02        # dropped, overexposed or occluded frames (never the first)
  twin:                       # what the twin has and LMEE has not (hardware/sim/twin.py)
    tangential_stiffness_N_per_mm: 0.5
    friction: 0.3
    backlash_deg: 0.1
  twin_hand: {}               # the twin's own geometry, e.g. {L_mm: 83.0}; default: config/hand.yaml
  camera:                     # pinhole model of the simulated camera
    f_px: 1800.0
    k1: -0.08
    k2: 0.02
    distance_mm: 400.0
    tilt_x_deg: 1.2
    tilt_y_deg: -0.8
    yaw_deg: 1.5
  scene:
    noise_sigma: 2.0
    blur_sigma_px: 0.7
