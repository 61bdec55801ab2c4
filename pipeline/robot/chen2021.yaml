# The compliant four-link robotic fish of Chen et al. 2021 (the pipeline's default robot).
# SI units; see docs/robot.md for every key.  Any subset of the keys may be given in a
# lab's own file: the rest keep these values.
name: chen2021
source: "Chen et al. 2021, tables 1-3; outline: the virtual tank's documented choices"

# paper table 3: L0 head, L1 and L2 servo-driven, L3 caudal fin.
#   lc: front joint (nose for L0) to the link's CM; area_x: surface area (axial
#   friction); area_y: transversal area (lateral drag); inertia: about the CM
links:
  - {mass: 1.40, length: 0.35, lc: 0.19,  area_x: 0.0722, area_y: 0.0215, inertia: 0.0609}
  - {mass: 0.15, length: 0.06, lc: 0.03,  area_x: 0.0127, area_y: 0.0042, inertia: 0.000247}
  - {mass: 0.08, length: 0.03, lc: 0.016, area_x: 0.0065, area_y: 0.0022, inertia: 0.000054}
  - {mass: 0.10, length: 0.11, lc: 0.03,  area_x: 0.0139, area_y: 0.0058, inertia: 0.000128}

# top-view outline (the paper gives only the lengths): full body width over the arclength
# from the nose, an ellipse to max_width at s_max_width, then a taper to the peduncle at J3;
# normals blended over +-joint_blend at J1 and J2; a forked caudal fin on L3
outline:
  max_width: 0.10
  s_max_width: 0.12
  peduncle_width: 0.022
  taper_power: 0.8
  joint_blend: 0.015
  fin_stalk: 0.02
  fin_stalk_width: 0.016
  fin_lobe_s: 0.118
  fin_half_span: 0.075
  fin_notch_s: 0.074
  n_side: 26
  n_fin_edge: 8
  fin_style: forked
  fin_thickness: 0.008

# paper table 2: ONE torsion spring's constant per build, g*mm/deg (null: rigid JN4)
joints:
  JN1: {ks_gmm_per_deg: 100.0}
  JN2: {ks_gmm_per_deg: 200.0}
  JN3: {ks_gmm_per_deg: 300.0}
  JN4: {ks_gmm_per_deg: null}

# paper table 1: Hopf CPG; steady joint amplitudes c*sqrt(A1), c*sqrt(A2) = 26.2, 30.3 deg
cpg: {A1: 19.08, A2: 25.50, h1: 4.0, h2: 5.0, c: 6.0, b: 0.0}

# the point the tracks report as (x0, y0): the head link's CM (behind_nose_m: null = links[0].lc)
tracked_point: {link: L0, behind_nose_m: null}
