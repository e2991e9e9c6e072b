"""What moves the arm: the motion primitives that the teacher, the pick-from-pile controller and
the hierarchy's skill executor are built from."""
