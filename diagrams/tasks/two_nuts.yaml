# Eight steps with two instances of one model: the cup into the box, one nut and then the other
# dropped into it, and the cup with both nuts onto the table. The format: docs/tasks.md.
name: two_nuts
description: The cup in the box, two nuts in the cup, the cup with both on the table.
objects:
- name: cup
  model: cup
  region: {low: [0.50, -0.15], high: [0.80, 0.15]}
- name: nut_a
  model: nut
  region: {low: [0.40, 0.30], high: [0.52, 0.50]}
- name: nut_b
  model: nut
  region: {low: [0.60, 0.30], high: [0.72, 0.50]}
landmarks:
- name: box
  model: box
  xy: [0.6, -0.5]
steps:
- pick: cup
- place: cup
  into: box
  jitter: 0.015
- pick: nut_a
- place: nut_a
  into: cup
  drop: true
- pick: nut_b
- place: nut_b
  into: cup
  drop: true
- pick: cup
- place: cup
  onto: table
  region: {low: [0.35, -0.05], high: [0.55, 0.15]}
