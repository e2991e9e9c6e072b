# What a task needs to know of tray.sdf, its frame at the centre of its base: a flat plate
# 240 mm x 160 mm, 12 mm thick, that objects are set onto.
outline: {half_size: [0.12, 0.08]}
height: 0.012
