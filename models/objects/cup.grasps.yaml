# User-defined grasp points of cup.sdf, in the cup's frame (metres). Each grasp is the pair
# of points where the two fingertip pads go, just outside the wall; the gripper closes along
# the line between them. A grasp is usable only where neither fingertip cube (cube_size wide,
# centred on the point) collides with anything. Six diameters, 30 degrees apart, 60 mm up.
cube_size: 0.012
grasps:
  - name: cup_0
    fingertip_a: [0.050000, 0.000000, 0.0600]
    fingertip_b: [-0.050000, -0.000000, 0.0600]
  - name: cup_1
    fingertip_a: [0.043301, 0.025000, 0.0600]
    fingertip_b: [-0.043301, -0.025000, 0.0600]
  - name: cup_2
    fingertip_a: [0.025000, 0.043301, 0.0600]
    fingertip_b: [-0.025000, -0.043301, 0.0600]
  - name: cup_3
    fingertip_a: [0.000000, 0.050000, 0.0600]
    fingertip_b: [-0.000000, -0.050000, 0.0600]
  - name: cup_4
    fingertip_a: [-0.025000, 0.043301, 0.0600]
    fingertip_b: [0.025000, -0.043301, 0.0600]
  - name: cup_5
    fingertip_a: [-0.043301, 0.025000, 0.0600]
    fingertip_b: [0.043301, -0.025000, 0.0600]
