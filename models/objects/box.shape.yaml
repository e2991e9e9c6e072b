# What a task needs to know of box.sdf, its frame at the centre of its base: 220 mm x 220 mm
# outside, 200 mm x 200 mm inside, 50 mm tall, a 10 mm floor.
outline: {half_size: [0.11, 0.11]}
height: 0.05
opening: {half_size: [0.10, 0.10]}
floor: 0.01
