# A first lab campaign, on the sim-lab rig: the drives in their own process behind an
# emulated USB-CAN adapter (slcan), the camera an MJPEG stream, as a lab's hand would be —
# SIMULATED (a physics model that is not the LMEE solver). Two grasp angles at coarse steps:
# a few minutes. `lmee queue add config/campaigns/first-sim-lab.yaml`, then `lmee queue run`.
campaign: first-sim-lab
results: results
rig: sim-lab
grasp_angles_deg: [2.4, 7.2]
repetitions: 1
protocol_step_deg: 2.0
frame_every_steps: 2
identify: {bootstrap: 0}
sensitivity: {points: 3}
