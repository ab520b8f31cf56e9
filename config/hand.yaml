# Hand and object parameters of the LMEE model (Inoue & Hirai, Table I and §VI-A).
#
# Every value carries its provenance:
#   paper       stated in the paper
#   measured    measured on our hand (none yet: a lab fills these in for its own hand)
#   assumed     our choice where the paper is silent; the reason is given
#   calibrated  chosen so that the model reproduces a number the paper reports
#
# Table I (L, W_fi, d_fi, E) is missing from our copy of the paper. Override any value
# without editing this file: `lmee simulate --set hand.L_mm=85 ...`.
# Units: mm, MPa (N/mm²). Keys are used verbatim everywhere (hand.L_mm, object.W_mm).

hand:
  a_mm:
    value: 20.0
    provenance: paper
    source: "§VI-A: the diameter of the fingertip is 40 mm"
  L_mm:
    value: 81.99
    provenance: calibrated
    source: >-
      §VI-C / Fig. 9: end points at about ±28 mm. With the other values here, the mean
      |x| at the end of Operation 2 over the five grasp angles (0.1 deg steps) is 28.00 mm
      (lmee.analysis.calibrate.calibrate_finger_length; tests/test_paper_claims.py checks it).
  W_fi_mm:
    value: 54.5
    provenance: assumed
    source: >-
      W_fi - d_fi = a + W_obj/2 = 44.5 mm: the fingertips just touch the object at
      theta = 0 with d = 0, the initial condition of Operation 1 (§V).
  d_fi_mm:
    value: 10.0
    provenance: assumed
    source: "a 20 mm thick finger (2 d_fi), plausible for the stepper-driven fingers of Fig. 6"
  E_MPa:
    value: 0.2
    provenance: assumed
    source: >-
      soft polyurethane rubber (§VI-A measured it by a tensile test; the value is not in
      our copy). E scales forces and energy only: the path does not depend on it.

object:
  W_mm:
    value: 49.0
    provenance: paper
    source: "§VI-A: the grasped object has 49 mm square"
  w_mm:
    value: 0.0
    provenance: paper
    source: "§V: the centre of gravity G and the geometric centre C are identical"
  h_mm:
    value: 0.0
    provenance: paper
    source: "§V: G = C"
