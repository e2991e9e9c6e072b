# Task 2 of the thesis: pick the cup, place it upright in the box on the robot's right, pick the
# nut, drop it into the cup, pick the cup with the nut and place it on the table.
# The format: docs/tasks.md. World frame: z up, origin on the table top under the UR10 base; the
# robot faces +x, so its right is -y. Units: metres, degrees where a key says deg.
name: task2
description: The thesis' task 2, the cup in the box, the nut in the cup, the cup on the table.
objects:
- name: cup
  model: cup
  region: {low: [0.50, -0.15], high: [0.80, 0.15]}   # 30 cm x 30 cm, any yaw
- name: nut
  model: nut
  region: {low: [0.45, 0.30], high: [0.65, 0.50]}    # 20 cm x 20 cm, any yaw
landmarks:
- name: box
  model: box
  xy: [0.6, -0.5]
steps:
- pick: cup
- place: cup
  into: box
  jitter: 0.015          # the teacher's spot, up to this far from the box's middle (x and y)
- pick: nut
- place: nut
  into: cup
  drop: true             # let go above the rim: it falls in
- pick: cup              # the nut goes with it
- place: cup
  onto: table
  region: {low: [0.35, -0.05], high: [0.55, 0.15]}
