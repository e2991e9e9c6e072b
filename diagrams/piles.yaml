# Task 1 of the thesis: homogeneous piles of cups or nuts in the bin, imaged from above.
# Dense by default (measured, 4 piles each: 15 cups stand 36 % on other cups and 75 % tilted
# over 20 degrees; 40 nuts lie 53 % tilted against their neighbours); diagrams/piles_sparse.yaml
# keeps the sparse piles of before (8 cups or 15 nuts, mostly one layer) for comparison.
# Loaded by hmlfd.grasping.piles.load_pile_scenario (typed: an unknown key is an error).
# World frame: z up, the bin's base centred on the origin.
plant_config:
  time_step: 0.005            # no grasping here; 5 ms settles a pile 2.5x faster than 2 ms
  contact_model: hydroelastic_with_fallback   # compliant objects settle; point contact never does
  discrete_contact_approximation: sap
directives:
- add_model: {name: bin, file: package://hmlfd/objects/bin.sdf}
- add_weld: {parent: world, child: bin::bin}
cameras:
# Overhead depth and label (mask) camera at one pose, 0.75 m above the bin floor, looking down.
- depth_port: depth
  label_port: label
  config:
    name: overhead
    width: 128
    height: 128
    focal: !FovDegrees {y: 40}
    z_near: 0.1
    z_far: 1.5
    X_PB:
      translation: [0.0, 0.0, 0.75]
      rotation: !Rpy {deg: [180, 0, 90]}   # camera z down; image rows run along the bin's long side
    rgb: false
    depth: true
    label: true
bin_model: bin
bin_inner_half_size: [0.20, 0.15]
bin_height: 0.15
bin_floor_height: 0.01
pile:
  counts: {cup: 15, nut: 40}
  grid_low: [-0.15, -0.10, 0.25]
  grid_high: [0.15, 0.10, 0.65]   # 5 layers of drop cells, 10 cm apart: 60 cells for 40 nuts
  grid_shape: [4, 3, 5]
  # the first second (the drop and its first impacts) in point contact, 8x cheaper than
  # hydroelastic; hydroelastic then settles the pile (benchmarks/piles.py measures both paths)
  fall_time: 1.0
  settle_measure: point_speed   # still: no point of any object faster than settle_speed ...
  settle_speed: 0.005           # ... m/s, for settle_hold (0.2 s: 1 mm at most)
# The open RG2 fingers (models/rg2) as they come straight down onto a grasp: a grasp is a
# positive label only if the depth image shows nothing in their way (labels.fingers_clear).
fingers:
  thickness: 0.012          # m along the closing axis
  width: 0.020              # m across it
  reach: 0.010              # m the fingertips go below the tcp
  opening_margin: 0.012     # m the fingers open beyond the widest grasp point pair
  max_opening: 0.11         # m, the RG2's widest
  clearance: 0.002          # m kept free around each finger and below the fingertips
