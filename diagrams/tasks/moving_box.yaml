# Task 2 with the box at a pose drawn per episode: up to 10 cm off its place in x and y and up to
# 30 degrees turned, so that where the cup goes must be read from where the box is. The format:
# docs/tasks.md.
name: moving_box
description: Task 2, the box up to 10 cm and 30 degrees off its place in each episode.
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
  xy_range: 0.10
  yaw_range_deg: 30
steps:
- pick: cup
- place: cup
  into: box
  jitter: 0.015
- pick: nut
- place: nut
  into: cup
  drop: true
- pick: cup
- place: cup
  onto: table
  region: {low: [0.35, -0.05], high: [0.55, 0.15]}
