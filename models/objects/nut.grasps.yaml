# User-defined grasp points of nut.sdf, in the nut's frame (metres): one fingertip pair
# across each pair of opposite flats, 12 mm above the bottom face. Same format as cup.grasps.yaml.
cube_size: 0.01
# the nut's middle (it is 20 mm thick): a nut on its other face is the same nut, and this point
# stays where it is when the nut turns over, while the frame's origin jumps 20 mm up
located_at: [0.0, 0.0, 0.010]
turns_over: true
grasps:
  - name: nut_0
    fingertip_a: [0.026000, 0.000000, 0.0120]
    fingertip_b: [-0.026000, -0.000000, 0.0120]
  - name: nut_1
    fingertip_a: [0.013000, 0.022517, 0.0120]
    fingertip_b: [-0.013000, -0.022517, 0.0120]
  - name: nut_2
    fingertip_a: [-0.013000, 0.022517, 0.0120]
    fingertip_b: [0.013000, -0.022517, 0.0120]
