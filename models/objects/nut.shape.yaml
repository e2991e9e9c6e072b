# What a task needs to know of nut.sdf, its frame at the centre of its bottom face: a hexagon
# 36 mm across flats, so 41.6 mm across corners (the outline is the circle through them), 20 mm
# thick. Its 20 mm bore holds nothing the gripper could put in, so it has no opening.
outline: {radius: 0.0208}
height: 0.02
