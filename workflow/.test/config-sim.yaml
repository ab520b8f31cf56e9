# A reduced campaign for CI: two grasp angles, coarse steps, the simulated rig.
campaign: ci
results: results
rig: sim
rig_set: {sim.speed: 50, can.channel: lmee-ci}
grasp_angles_deg: [2.4, 7.2]
repetitions: 1
protocol_step_deg: 1.0
frame_every_steps: 1
