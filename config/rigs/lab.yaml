# A lab rig: two CiA 402 stepper drives (Nanotec, Trinamic, maxon, ...) on SocketCAN.
# Bring the interface up first, e.g.:  sudo ip link set can0 up type can bitrate 1000000
# Then:  lmee rig check --rig lab   (the bus, each drive, limits, the camera: ok or FAIL + fix)
#        lmee rig home --rig lab    (joint zero: CiA 402 homing with hand.homing, below)
#        lmee rig calibrate --rig lab   (lay the checkerboard when asked: the calibration file runs use)
# A run refuses drives not homed since their power-up, unless hand.absolute_encoders is true.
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
  absolute_encoders: false    # true only if the drives keep their zero over a power cycle
  homing:                     # CiA 402 homing (mode 6), run by `lmee rig home`
    method: 37                # 37 (or 35): the current position is home -- set both fingers straight
                              # (θ = 0) by hand first; 21 / 19: a home switch on the negative /
                              # positive side (digital input 0x60FD bit 2), home at its edge
    speed_deg_s: 5.0          # searching for the switch
    zero_speed_deg_s: 0.5     # the last part, onto the edge
    acceleration_deg_s2: 50.0
    offset_deg: 0.0           # the joint angle at the home position (0x607C, home offset)
    timeout_s: 60.0
camera:
  backend: opencv             # or mjpeg: an MJPEG-over-HTTP stream (IP camera, mjpg-streamer, µStreamer)
  device: 0                   # cv2.VideoCapture index or a stream URL (mjpeg: the stream's http:// URL)
  width_px: 640
  height_px: 480
  exposure: null              # null: the camera's automatic exposure
  frame_every_steps: 1
  grab_retries: 3
  calibration_frame: file     # the calibration file of `lmee rig calibrate` (ask: prompt before each run,
                              # at a terminal only; a queued run never prompts)
  calibration_file: null      # null: ~/.local/state/lmee/calibration/<rig>.json ($LMEE_CALIBRATION_DIR)
  calibration_max_age_h: 24   # a run refuses an older calibration, or one from another camera
  frame_time: auto            # a frame is fresh by its own time stamp (V4L2 buffer time, the stream's
                              # X-Timestamp) where it has one; arrival: by arrival only (a camera on
                              # another clock)
  latency_s: 0.1              # frames without a time stamp: exposure start -> arrival, at most; a grab
                              # waits for a frame arriving this much after it asked (an assumption)
marker: {width_mm: 40.0, height_mm: 20.0}   # the black paper on the object
calibration:
  board_cols: 9
  board_rows: 7
  square_mm: 8.0
  distortion: true
