# What a task needs to know of table.sdf: its 1.6 m x 1.4 m top, whose centre lies 0.45 m in
# front of the model's origin (the UR10 base stands at the origin, on the top face).
outline: {half_size: [0.8, 0.7], centre: [0.45, 0.0]}
height: 0.05
