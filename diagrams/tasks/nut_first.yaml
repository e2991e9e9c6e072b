# The nut into the cup where the cup stands, then the cup with the nut into the box: a different
# order of objects, whose first place is relative to an object the robot never placed (the cup
# is found where it starts). The format: docs/tasks.md.
name: nut_first
description: The nut into the standing cup, then the cup with the nut into the box.
objects:
- name: cup
  model: cup
  region: {low: [0.50, -0.15], high: [0.80, 0.15]}
- name: nut
  model: nut
  region: {low: [0.45, 0.30], high: [0.65, 0.50]}
landmarks:
- name: box
  model: box
  xy: [0.6, -0.5]
steps:
- pick: nut
- place: nut
  into: cup
  drop: true
- pick: cup
- place: cup
  into: box
  jitter: 0.015
