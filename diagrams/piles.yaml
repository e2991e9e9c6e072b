# Task 1 of the thesis: homogeneous piles of cups or nuts in the bin, imaged from above.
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
  counts: {cup: 8, nut: 15}
  grid_low: [-0.15, -0.10, 0.25]
  grid_high: [0.15, 0.10, 0.45]
  grid_shape: [4, 3, 3]
# The open RG2 fingers (models/rg2) as they come straight down onto a grasp: a grasp is a
# positive label only if the depth image shows nothing in their way (labels.fingers_clear).
fingers:
  thickness: 0.012          # m along the closing axis
  width: 0.020              # m across it
  reach: 0.010              # m the fingertips go below the tcp
  opening_margin: 0.012     # m the fingers open beyond the widest grasp point pair
  max_opening: 0.11         # m, the RG2's widest
  clearance: 0.002          # m kept free around each finger and below the fingertips
