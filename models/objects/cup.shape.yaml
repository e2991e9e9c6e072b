# What a task needs to know of cup.sdf (hmlfd/world/task.py Shape), its frame at the centre of
# its base: 75 mm across, 100 mm tall, a 6 mm wall (63 mm opening) on an 8 mm bottom.
outline: {radius: 0.0375}
height: 0.10
opening: {radius: 0.0315}
floor: 0.008
