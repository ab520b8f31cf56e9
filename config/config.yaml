# The paper's campaign on the simulated rig (make reproduce). Every key is described,
# with its default, in workflow/schemas/config.schema.yaml.
campaign: paper
rig: sim                       # sim | lab (config/rigs/<rig>.yaml)
rig_set:
  sim.speed: 50                # the emulated drives' clock, times real time
grasp_angles_deg: [2.4, 3.6, 4.8, 6.0, 7.2]
repetitions: 1
protocol_step_deg: 0.1
frame_every_steps: 2
vision: {threshold: otsu, min_area_px: 200, min_axis_ratio: 1.15, reject_border: true}
marker: {width_mm: 40.0, height_mm: 20.0}
calibration: {source: auto, board_cols: 9, board_rows: 7, square_mm: 8.0, distortion: true}
simulation: {solver: exact, step_deg: null}
claim: {end_point_mm: 28.0, floor_mm: 1.0, k_sigma: 4.0}
archive: null
