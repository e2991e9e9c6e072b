# The workcell: the UR10 with the RG2 on the table, the wrist cameras, the teacher, the recorder and
# the replay hierarchy. The task it does is a file of its own (task_file, or --task FILE; the
# objects and landmarks the task names are added to the plant from it): by default task 2 of the
# thesis, diagrams/tasks/task2.yaml. Loaded by hmlfd.world.scenario.load_scenario (typed: an
# unknown key is an error).
# World frame: z up, origin on the table top under the UR10 base; the robot faces +x, so its
# right is -y. Units: metres, radians unless a key says deg.
# The station: what a Drake hardware-station scenario holds (plant, models, cameras, drivers).
station:
  plant_config:
    time_step: 0.002          # point contact + SAP holds a cup at 1-2 ms (DESIGN.md)
    contact_model: point
    discrete_contact_approximation: sap
  directives:
  - add_model: {name: table, file: package://hmlfd/objects/table.sdf}
  - add_weld: {parent: world, child: table::table}
  - add_model: {name: ur10, file: package://hmlfd/ur10/ur10.urdf}
  - add_weld:
      parent: table::table
      child: ur10::base_link
      X_PC: {rotation: !Rpy {deg: [0, 0, 180]}}   # DH base frame faces -x; turn it to face +x
  - add_model: {name: rg2, file: package://hmlfd/rg2/rg2.sdf}
  - add_weld: {parent: ur10::tool0, child: rg2::rg2_base}
  cameras:
  # Wrist stereo pair, one on each side of the gripper (across the finger axis), looking along
  # the approach direction; and a depth camera in the middle, just below the housing.
  - rgb_port: rgb_left
    config:
      name: wrist_left
      width: 128
      height: 128
      focal: !FovDegrees {y: 75}
      clipping_near: 0.01
      X_PB: {base_frame: rg2::rg2_base, translation: [0.0, 0.05, 0.08]}
      rgb: true
  - rgb_port: rgb_right
    config:
      name: wrist_right
      width: 128
      height: 128
      focal: !FovDegrees {y: 75}
      clipping_near: 0.01
      X_PB: {base_frame: rg2::rg2_base, translation: [0.0, -0.05, 0.08]}
      rgb: true
  - depth_port: depth
    config:
      name: wrist_depth
      width: 128
      height: 128
      focal: !FovDegrees {y: 75}
      clipping_near: 0.01
      z_near: 0.02
      z_far: 2.0
      X_PB: {base_frame: rg2::rg2_base, translation: [0.0, 0.0, 0.112]}
      rgb: false
      depth: true
  arm:
    model_instance: ur10
    home: [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
  gripper:
    model_instance: rg2
# The task file (relative to diagrams/), and the teacher, the recorder and the replay hierarchy.
task_file: tasks/task2.yaml
demonstrator:
  # Algorithm 1's "joint limits retrieved randomly from a set of predefined valid joint values":
  # each episode draws one set, which decides the wrist branch of every IK solution.
  joint_limit_sets:
  - name: wrist_down
    lower: [-3.1416, -3.1416, -3.1416, -6.2832, -3.1416, -6.2832]
    upper: [3.1416, 0.0, 3.1416, 6.2832, 0.0, 6.2832]
  - name: wrist_up
    lower: [-3.1416, -3.1416, -3.1416, -6.2832, 0.0, -6.2832]
    upper: [3.1416, 0.0, 3.1416, 6.2832, 3.1416, 6.2832]
recorder:
  rate_hz: 10.0
hierarchy:
  # Replay (hmlfd/replay/hierarchy.py), the same for every task: what it does is learned from the
  # task's demonstrations (learn_places.py), how it finds each object comes from the object's
  # shape file. A grasp skill looks through the wrist depth camera from search_height above the
  # support, searching +-search_reach around where the object should be; looks again from
  # view_height above the best grasp it found; and the arm executes the grasp it proposes then
  # through IK (motion), up to motion.lift_height. A place skill carries the object to its
  # learned target and lets it go.
  search_height: 0.45
  search_reach: 0.30
  view_height: 0.25
  motion:
    approach_height: 0.10
    lift_height: 0.20
    speed_fraction: 0.5
    min_tcp_height: 0.012
    # the joint limits the skills' IK solves within: both of the teacher's wrist branches
    joint_lower: [-3.1416, -3.1416, -3.1416, -6.2832, -3.1416, -6.2832]
    joint_upper: [3.1416, 0.0, 3.1416, 6.2832, 3.1416, 6.2832]
  # an evaluated episode ends as failed when for stall_time seconds no new step passed and no
  # step's predicate came to hold or ceased to (a recovery does steps again)
  stall_time: 20.0
  # the support is the most populated support_bin of the seen points' heights; points nearer
  # the camera than self_margin beyond the tcp are the gripper itself
  support_bin: 0.01
  self_margin: 0.015
  # grasps of one pick the task controller tries before it gives up on it
  max_attempts: 3
  # the hand-written stand-in beside the learned controller (mode fixed_order): the
  # demonstrated order, each grasp started next_grasp_wait seconds after the last skill ended
  next_grasp_wait: 8.0
