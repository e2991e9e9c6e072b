station:
  plant_config:
    time_step: 0.002
    use_sampled_output_ports: true
    penetration_allowance: 0.001
    stiction_tolerance: 0.0001
    contact_model: point
    discrete_contact_approximation: sap
    sap_near_rigid_threshold: 1.0
    contact_surface_representation: polygon
    adjacent_bodies_collision_filters: true
  directives:
  - add_model:
      file: package://hmlfd/objects/table.sdf
      name: table
      default_joint_positions: {}
      default_free_body_pose: {}
  - add_weld:
      parent: world
      child: table::table
  - add_model:
      file: package://hmlfd/ur10/ur10.urdf
      name: ur10
      default_joint_positions: {}
      default_free_body_pose: {}
  - add_weld:
      parent: table::table
      child: ur10::base_link
      X_PC:
        translation: [0.0, 0.0, 0.0]
        rotation: !Rpy
          deg: [0.0, 0.0, 180.0]
  - add_model:
      file: package://hmlfd/rg2/rg2.sdf
      name: rg2
      default_joint_positions: {}
      default_free_body_pose: {}
  - add_weld:
      parent: ur10::tool0
      child: rg2::rg2_base
  - add_model:
      file: package://hmlfd/objects/box.sdf
      name: box
      default_joint_positions: {}
      default_free_body_pose: {}
  - add_weld:
      parent: table::table
      child: box::box
      X_PC:
        translation: [0.6, -0.5, 0.0]
        rotation: {}
  - add_model:
      file: package://hmlfd/objects/cup.sdf
      name: cup
      default_joint_positions: {}
      default_free_body_pose: {}
  - add_model:
      file: package://hmlfd/objects/nut.sdf
      name: nut
      default_joint_positions: {}
      default_free_body_pose: {}
  cameras:
  - config:
      width: 128
      height: 128
      focal: !FovDegrees
        y: 75.0
      clipping_near: 0.01
      clipping_far: 500.0
      z_near: 0.1
      z_far: 5.0
      X_PB:
        base_frame: rg2::rg2_base
        translation: [0.0, 0.05, 0.08]
        rotation: {}
      X_BC:
        translation: [0.0, 0.0, 0.0]
        rotation: {}
      X_BD:
        translation: [0.0, 0.0, 0.0]
        rotation: {}
      renderer_name: default
      renderer_class: ''
      background:
        rgba: [0.8, 0.8980392156862745, 1.0, 1.0]
      name: wrist_left
      fps: 10.0
      capture_offset: 0.0
      output_delay: 0.0
      rgb: true
      depth: false
      label: false
      show_rgb: false
      do_compress: true
      lcm_bus: default
    rgb_port: rgb_left
    depth_port: ''
    label_port: ''
  - config:
      width: 128
      height: 128
      focal: !FovDegrees
        y: 75.0
      clipping_near: 0.01
      clipping_far: 500.0
      z_near: 0.1
      z_far: 5.0
      X_PB:
        base_frame: rg2::rg2_base
        translation: [0.0, -0.05, 0.08]
        rotation: {}
      X_BC:
        translation: [0.0, 0.0, 0.0]
        rotation: {}
      X_BD:
        translation: [0.0, 0.0, 0.0]
        rotation: {}
      renderer_name: default
      renderer_class: ''
      background:
        rgba: [0.8, 0.8980392156862745, 1.0, 1.0]
      name: wrist_right
      fps: 10.0
      capture_offset: 0.0
      output_delay: 0.0
      rgb: true
      depth: false
      label: false
      show_rgb: false
      do_compress: true
      lcm_bus: default
    rgb_port: rgb_right
    depth_port: ''
    label_port: ''
  - config:
      width: 128
      height: 128
      focal: !FovDegrees
        y: 75.0
      clipping_near: 0.01
      clipping_far: 500.0
      z_near: 0.02
      z_far: 2.0
      X_PB:
        base_frame: rg2::rg2_base
        translation: [0.0, 0.0, 0.112]
        rotation: {}
      X_BC:
        translation: [0.0, 0.0, 0.0]
        rotation: {}
      X_BD:
        translation: [0.0, 0.0, 0.0]
        rotation: {}
      renderer_name: default
      renderer_class: ''
      background:
        rgba: [0.8, 0.8980392156862745, 1.0, 1.0]
      name: wrist_depth
      fps: 10.0
      capture_offset: 0.0
      output_delay: 0.0
      rgb: false
      depth: true
      label: false
      show_rgb: false
      do_compress: true
      lcm_bus: default
    rgb_port: ''
    depth_port: depth
    label_port: ''
  arm:
    model_instance: ur10
    kp: [4000.0, 4000.0, 3000.0, 800.0, 800.0, 500.0]
    kd: [400.0, 400.0, 300.0, 60.0, 60.0, 40.0]
    home: [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
  gripper:
    model_instance: rg2
    body: rg2_base
    tcp_frame: tcp
    kp: 2000.0
    kd: 20.0
    max_opening: 0.11
task:
  cup_model: cup
  nut_model: nut
  box_model: box
  cup_region:
    low: [0.5, -0.15]
    high: [0.8, 0.15]
  nut_region:
    low: [0.45, 0.3]
    high: [0.65, 0.5]
  place_region:
    low: [0.35, -0.05]
    high: [0.55, 0.15]
  cup_height: 0.1
  cup_inner_radius: 0.0315
  cup_outer_radius: 0.0375
  box_inner_half_size: 0.1
  box_outer_half_size: 0.11
  box_floor_height: 0.01
  upright_tolerance_deg: 15.0
  lifted_height: 0.05
  held_distance: 0.08
  resting_tolerance: 0.012
demonstrator:
  joint_limit_sets:
  - name: wrist_down
    lower: [-3.1416, -3.1416, -3.1416, -6.2832, -3.1416, -6.2832]
    upper: [3.1416, 0.0, 3.1416, 6.2832, 0.0, 6.2832]
  speed_fraction: [0.35, 0.5]
  approach_height: [0.08, 0.14]
  lift_height: [0.18, 0.26]
  box_target_jitter: 0.015
  drop_clearance: 0.03
  place_clearance: 0.01
  grasp_choices: 1
  update_period: 0.02
  command_noise: 0.03
  approach_jitter: 0.03
  cup_shift: 0.03
recorder:
  rate_hz: 10.0
  max_depth: 2.0
hierarchy:
  grasp_objects: [cup, nut, cup]
  search_height: 0.45
  search_reach: 0.3
  view_height: 0.25
  motion:
    approach_height: 0.1
    lift_height: 0.2
    speed_fraction: 0.4
    min_tcp_height: 0.012
    joint_lower: [-3.1416, -3.1416, -3.1416, -6.2832, -3.1416, -6.2832]
    joint_upper: [3.1416, 0.0, 3.1416, 6.2832, 3.1416, 6.2832]
  stall_time: 20.0
  support_bin: 0.01
  self_margin: 0.015
  places: skills
  locate_rise:
    cup: 0.06
    nut: 0.01
  locate_reach:
    cup: 0.07
    nut: 0.035
  next_grasp_wait: 8.0
max_episode_time: 90.0

