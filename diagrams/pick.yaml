# Task 1 executed: the UR10 + RG2 picks one object out of a pile in the bin, where the grasp
# skill (or a baseline) says. Loaded by hmlfd.grasping.pick.load_pick_scenario (typed).
# The bin stands on the table in front of the robot; the overhead depth camera is fixed to the
# bin at the same pose as in piles.yaml, so a skill trained on generated piles sees the same
# images. Piles come from the pile scenario and are moved into this bin as they lay.
pile_scenario: piles.yaml        # relative to this file
station:
  plant_config:
    time_step: 0.005             # measured: oracle picks hold a nut and a cup at 5 ms (2.2x faster than 2 ms)
    contact_model: hydroelastic_with_fallback   # the piles' compliant objects, as they settled
    discrete_contact_approximation: sap
  directives:
  - add_model: {name: table, file: package://hmlfd/objects/table.sdf}
  - add_weld: {parent: world, child: table::table}
  - add_model: {name: ur10, file: package://hmlfd/ur10/ur10.urdf}
  - add_weld:
      parent: table::table
      child: ur10::base_link
      X_PC: {rotation: !Rpy {deg: [0, 0, 180]}}   # face +x, as in workcell.yaml
  - add_model: {name: rg2, file: package://hmlfd/rg2/rg2.sdf}
  - add_weld: {parent: ur10::tool0, child: rg2::rg2_base}
  - add_model: {name: bin, file: package://hmlfd/objects/bin.sdf}
  - add_weld:
      parent: table::table
      child: bin::bin
      X_PC: {translation: [0.80, 0.0, 0.0]}
  cameras:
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
        base_frame: bin::bin
        translation: [0.0, 0.0, 0.75]
        rotation: !Rpy {deg: [180, 0, 90]}
      rgb: false
      depth: true
      label: true
  arm:
    model_instance: ur10
    # Tcp at (0.49, 0.16, 0.42) m: outside the overhead camera's view of the bin (x 0.6-1.0).
    home: [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
  gripper:
    model_instance: rg2
pick:
  motion:                        # the grasp from above (the replay hierarchy's has the same keys)
    approach_height: 0.10        # m above the grasp, where the descent to the grasp starts
    lift_height: 0.20            # m lifted after closing
    speed_fraction: 0.5          # of the UR10 joint speed limits
    min_tcp_height: 0.012        # m above the bin floor: the fingertips reach 10 mm below the tcp
    # the joint limits the pick's IK solves within: the wrist-down branch
    joint_lower: [-3.1416, -3.1416, -3.1416, -6.2832, -3.1416, -6.2832]
    joint_upper: [3.1416, 0.0, 3.1416, 6.2832, 0.0, 6.2832]
  success_lift: 0.10             # m an object must rise ...
  hold_time: 1.0                 # ... and stay up this long, gripper closed, to count
  max_time: 15.0                 # s of simulated time before a pick is called failed
  # N per finger, in place of the RG2's 40 N: at 5 ms the full force pushed a finger 9 mm into a
  # cup's 6 mm wall and through it, closing on nothing (docs/grasping.md, "Fingers through a cup
  # wall"). Nuts keep 40 N.
  grip_force: {cup: 15}
