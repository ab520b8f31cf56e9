# The paper's campaign on the simulated rig (make reproduce). Every key is described, with
# its default, in workflow/schemas/config.schema.yaml; only what this campaign sets is here
# (vision, marker, calibration, simulation and claim settings are the defaults).
campaign: paper
rig: sim                       # sim | lab (config/rigs/<rig>.yaml)
rig_set:
  sim.speed: 100               # the emulated drives' clock, times real time (the poses are the same
                               # bit for bit at 50, 100 and 200: the simulated physics is quasi-static)
grasp_angles_deg: [2.4, 3.6, 4.8, 6.0, 7.2]
repetitions: 1
protocol_step_deg: 0.1
frame_every_steps: 2
