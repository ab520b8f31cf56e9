$schema: "https://json-schema.org/draft/2020-12/schema"
title: LMEE campaign
description: >
  One campaign: which rig, which grasp angles and repetitions, the protocol's step and
  frame rate, the vision and simulation settings, and the claim to test. Every key has a
  default; config/config.yaml is the paper's campaign on the simulated rig.
type: object
additionalProperties: false
properties:
  campaign:
    description: Name; outputs go to <results>/<campaign>/.
    type: string
    pattern: "^[A-Za-z0-9._-]+$"
    default: paper
  results:
    description: Directory of all outputs (git-ignored).
    type: string
    default: results
  rig:
    description: sim (emulated drives, twin physics, rendered camera), sim-lab (the same, the drives
      in their own process behind an emulated slcan USB-CAN adapter) or lab (the real hand).
    enum: [sim, sim-lab, lab]
    default: sim
  rig_config:
    description: Rig config file; null for config/rigs/<rig>.yaml.
    type: [string, "null"]
    default: null
  rig_set:
    description: Overrides of rig config keys, dotted (e.g. sim.speed, can.channel).
    type: object
    additionalProperties: {type: [string, number, boolean, integer]}
    default: {}
  params:
    description: Hand and object parameters with provenance.
    type: string
    default: config/hand.yaml
  grasp_angles_deg:
    description: Joint angle of Operation 1 for each run (the paper, 2.4 to 7.2 deg by 1.2); may be empty when added_runs plans the runs.
    type: array
    uniqueItems: true
    items: {type: number, exclusiveMinimum: 0, maximum: 14}
    default: [2.4, 3.6, 4.8, 6.0, 7.2]
  repetitions:
    description: Runs per grasp angle (run ids g<angle>deg_r<n>).
    type: integer
    minimum: 1
    maximum: 100
    default: 1
  added_runs:
    description: "Runs added after grasp angles x repetitions, one per entry (an adaptive campaign's designed runs, lmee design): a grasp angle (the paper's protocol), or {grasp_angle_deg, rotation_deg} for a run whose Operation 2 rotates by rotation_deg instead of the paper's 20 (its run id says _rot<deg>; the paper's figures and claims compare only the paper's protocol, identification uses every run). A run already planned gets its next repetition number; the list only grows, so a run id never changes meaning. No default is filled in (a campaign that leaves it out keeps its config hash)."
    type: array
    items:
      oneOf:
        - {type: number, exclusiveMinimum: 0, maximum: 14}
        - type: object
          additionalProperties: false
          required: [grasp_angle_deg]
          properties:
            grasp_angle_deg: {type: number, exclusiveMinimum: 0, maximum: 14}
            rotation_deg: {type: number, exclusiveMinimum: 0, maximum: 45, default: 20.0}
  protocol_step_deg:
    description: Joint increment of one basic motion, deg.
    type: number
    exclusiveMinimum: 0
    maximum: 2
    default: 0.1
  frame_every_steps:
    description: A camera frame after every n-th basic motion (and at the end of every operation).
    type: integer
    minimum: 1
    default: 2
  vision:
    description: Blob detection (lmee.vision.blob.VisionSettings).
    type: object
    additionalProperties: false
    default: {}
    properties:
      threshold:
        description: otsu or a fixed grey level 0..255.
        oneOf: [{const: otsu}, {type: integer, minimum: 0, maximum: 255}]
        default: otsu
      min_area_px: {description: Smallest marker blob, px., type: integer, minimum: 1, default: 200}
      min_axis_ratio: {description: Major/minor axis ratio below which the orientation is undefined., type: number, minimum: 1, default: 1.15}
      reject_border: {description: A blob touching the frame edge is unusable., type: boolean, default: true}
  marker:
    description: The black paper on the object (must not be square).
    type: object
    additionalProperties: false
    default: {}
    properties:
      width_mm: {description: Long side, mm., type: number, exclusiveMinimum: 0, default: 40.0}
      height_mm: {description: Short side, mm., type: number, exclusiveMinimum: 0, default: 20.0}
  calibration:
    description: Pixel to mm (lmee.vision.calibration.CalibrationSettings).
    type: object
    additionalProperties: false
    default: {}
    properties:
      source: {description: "auto (the run's record, its checkerboard frame, the marker size), record, checkerboard or marker.", enum: [auto, record, checkerboard, marker], default: auto}
      board_cols: {description: Inner corners per row., type: integer, minimum: 3, default: 9}
      board_rows: {description: Inner corners per column., type: integer, minimum: 3, default: 7}
      square_mm: {description: Checkerboard square, mm., type: number, exclusiveMinimum: 0, default: 8.0}
      distortion: {description: Also fit radial lens distortion., type: boolean, default: true}
  simulation:
    description: The LMEE simulation compared with the runs.
    type: object
    additionalProperties: false
    default: {}
    properties:
      solver: {description: exact (fast) or nelder-mead (the paper's search)., enum: [exact, nelder-mead], default: exact}
      step_deg: {description: Basic motion of the simulation, deg; null for protocol_step_deg., type: [number, "null"], exclusiveMinimum: 0, default: null}
  claim:
    description: The paper's claims and how they are tested (lmee.analysis.endpoints.claim_verdict for the end points, lmee.analysis.claims for all five).
    type: object
    additionalProperties: false
    default: {}
    properties:
      end_point_mm: {description: The end point the paper reports, mm., type: number, exclusiveMinimum: 0, default: 28.0}
      floor_mm: {description: Smallest tolerance (the paper says "about"), mm., type: number, exclusiveMinimum: 0, default: 1.0}
      k_sigma: {description: Tolerance in units of the measured repeatability., type: number, exclusiveMinimum: 0, default: 4.0}
      resolution_mm: {description: "Smallest difference a claim of 'more than' is judged on (the sink, claim 1): about half a pixel of a camera like the paper's, mm.", type: number, exclusiveMinimum: 0, default: 0.1}
      s_shape_min_rel: {description: "Smallest S (claim 3: how much flatter θ(x) is at a sweep's ends than the straight line) that counts as explicit, as a fraction of the sweep's θ half-range (the paper's 'about', 1 of 28).", type: number, exclusiveMinimum: 0, maximum: 1, default: 0.036}
  identify:
    description: Fitting the hand's geometry to the runs (lmee.analysis.identify.identify).
    type: object
    additionalProperties: false
    default: {}
    properties:
      params:
        description: Parameters to fit (hand.E_MPa is not identifiable and refused).
        type: array
        minItems: 1
        items: {enum: [hand.L_mm, hand.d_fi_mm, hand.W_fi_mm, hand.a_mm, object.W_mm]}
        default: [hand.L_mm, hand.d_fi_mm]
      bootstrap: {description: Bootstrap refits over runs (0 for none)., type: integer, minimum: 0, default: 30}
      determined_within: {description: "Report a parameter not determined when its 95 % interval (model error included) is wider than ± this fraction of its value.", type: number, exclusiveMinimum: 0, maximum: 1, default: 0.1}
  sensitivity:
    description: How the end-point claim moves with each parameter (lmee.analysis.identify.sensitivity).
    type: object
    additionalProperties: false
    default: {}
    properties:
      params:
        description: Parameters to sweep.
        type: array
        minItems: 1
        items: {enum: [hand.L_mm, hand.d_fi_mm, hand.W_fi_mm, hand.a_mm, object.W_mm]}
        default: [hand.L_mm, hand.d_fi_mm, hand.W_fi_mm, hand.a_mm]
      rel_range: {description: Sweep each parameter over ± this fraction of its value., type: number, exclusiveMinimum: 0, maximum: 0.3, default: 0.1}
      points: {description: Points per parameter., type: integer, minimum: 3, default: 250}
  analysis:
    description: "Analyse what is recorded (the default, true); false: record the runs only - acquisition and nothing after it, the runs reanalysed later (archive:, or this set back to true). Not with archive. No default is filled in, so a campaign that leaves it out keeps its config hash."
    type: boolean
  adaptive:
    description: "An adaptive campaign (lmee queue add --adaptive): after the campaign the queue's worker identifies the hand, designs the next runs (lmee design) and queues this campaign again with them (added_runs) until every target is met, the run budget is spent or the best proposal's predicted gain is negligible. No default is filled in."
    type: object
    additionalProperties: false
    required: [targets, max_runs]
    properties:
      targets:
        description: "Wanted 95 % half-width of fitted parameters (identify.params), e.g. {hand.L_mm: 0.05}."
        type: object
        minProperties: 1
        propertyNames: {enum: [hand.L_mm, hand.d_fi_mm, hand.W_fi_mm, hand.a_mm, object.W_mm]}
        additionalProperties: {type: number, exclusiveMinimum: 0}
      max_runs: {description: The run budget - every run of the campaign counted, its first ones included., type: integer, minimum: 1}
      batch: {description: Runs designed per step., type: integer, minimum: 1, default: 1}
      candidates: {description: "Candidate runs (as lmee design --candidates): grasp angles, and Operation 2's rotations to choose from (the paper's 20 deg alone unless given; a run's joints stay within the rig's hand.limits_deg).", type: string, pattern: "^grasp_angle_deg=[0-9.]+:[0-9.]+:[0-9.]+( rotation_deg=[0-9.]+:[0-9.]+:[0-9.]+)?$", default: "grasp_angle_deg=1.2:9.6:0.3"}
      criterion: {description: D (log det) or A (trace of the inverse)., enum: [D, A], default: D}
      min_gain: {description: "Stop when the best proposal would shrink no unmet target's half-width by this fraction or more (and when the rest of the budget spent on runs like it would still leave a target unmet).", type: number, exclusiveMinimum: 0, maximum: 1, default: 0.01}
      history:
        description: "The steps so far (written by the worker; read by the report's adaptive plot): runs, achieved and predicted half-widths."
        type: array
        default: []
        items: {type: object}
  review:
    description: Also write a Foxglove review file per run (review/<run>.mcap; lmee review) - off by default, they duplicate the frames.
    type: boolean
    default: false
  archive:
    description: Reanalysis of recorded runs instead of acquiring; null to acquire. The runs are files or globs (runs), a run catalogue's query (query, catalog), or both.
    type: [object, "null"]
    default: null
    additionalProperties: false
    properties:
      runs:
        description: Run files or glob patterns; the files are only read, never modified.
        type: array
        minItems: 1
        items: {type: string}
      query:
        description: "Filters of `lmee runs list` (e.g. [rig=lab, grasp_angle_deg>=4.8, state=complete]); the selection is frozen into the campaign folder's manifest.json (paths and sha256) on first use."
        type: array
        minItems: 1
        items: {type: string}
      catalog:
        description: The catalogue the query reads (a URL or an SQLite file; default $LMEE_CATALOG, else results/catalog.sqlite).
        type: string
    anyOf:
      - required: [runs]
      - required: [query]
