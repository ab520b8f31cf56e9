# The simulated rig in lab mode: the emulated CiA 402 drives run in a process of their own
# behind an emulated USB-CAN adapter speaking slcan (Lawicel) on a pseudo-terminal, as a
# CANable or USBtin appears; the master opens it with python-can's own slcan backend, as a
# lab does (can.interface: slcan, can.channel: /dev/ttyACM0 there). Frames take their
# transmission time at the bit rate. The camera is served as an MJPEG stream on 127.0.0.1,
# each frame with its exposure time (X-Timestamp, as mjpg-streamer sends it), and read by
# the lab's mjpeg backend. Otherwise as sim.yaml.
kind: sim
can:
  interface: slcan            # python-can interface
  channel: auto               # the emulated adapter's pty (/dev/pts/N), chosen when the rig opens
  bitrate: 1000000
  options: {sleep_after_open: 0}   # python-can Bus arguments: the emulated adapter answers at once (a real
                                   # adapter may need python-can's default 2 s after the port opens: remove it)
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
  sdo_timeout_s: 1.0            # (as sim.yaml's: the emulated drives' process shares this PC's cores; a CI run's
                                # three-rig test once waited past 0.3 s for an answer at bring-up, a real drive's not)
  heartbeat_period_ms: 100
  heartbeat_timeout_factor: 5.0   # the emulated drives share this PC's two cores: its load delays their
                                  # heartbeats (310 ms seen under the full test suite), a real drive's not
camera:                       # the lab's stream backend on the rendered camera's MJPEG stream
  backend: mjpeg              # opencv (cv2.VideoCapture) reads it too, but without the frames' time stamps
  device: auto                # http://127.0.0.1:PORT/stream of the stream below, chosen when the rig opens
  width_px: 640
  height_px: 480
  frame_every_steps: 1        # a frame after every basic motion
  calibration_frame: auto     # the stream shows the checkerboard for one fresh frame before the run
  frame_time: auto            # a frame is fresh if its X-Timestamp is after the grab's request
  latency_s: 0.06             # for frames without a time stamp: exposure start -> arrival, at most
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
  stream: {fps: 30.0, latency_s: 0.03, quality: 95}   # the MJPEG-over-HTTP camera on 127.0.0.1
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
