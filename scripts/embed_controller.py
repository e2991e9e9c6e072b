#!/usr/bin/env python3
"""Embedding example: the learned controller in a diagram of your own.

This script does not use hmlfd's station. It builds a plant from our model files with its own
choices (no gravity on the arm instead of a feed-forward compensator, a cup on the table), adds
the learned controller as one system (`LearnedController`), places the cameras it was trained
with on the gripper (`add_cameras`), wires its inputs through the observation adapters and its
two commands to the plant, and simulates. `add_controller` is the README's embedding snippet;
read the script as the template for putting the controller into another Drake diagram. Its
JSON says what happened.

    embed_controller.py --policy runs/demo/policy --seconds 3 [--html embed.html] [--json]
"""

import time
from pathlib import Path

import numpy as np
from pydrake.geometry import MeshcatVisualizer
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import PdControllerGains
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import MatrixGain, StateInterpolatorWithDiscreteDerivative

from hmlfd.cli import ArgumentParser, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.learning.bundle import load_bundle
from hmlfd.replay.controller import LearnedController
from hmlfd.viewer import add_meshcat_arguments, meshcat_from_args
from hmlfd.world.models import make_parser
from hmlfd.world.station import add_arm_joints, add_frame_pose, add_gripper_opening

HOME = [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
TIME_STEP = 0.002


def build_my_plant(builder):
    """The user's side: a plant with the UR10, the RG2 and a cup, its PD drivers, no controller.
    Returns (plant, scene_graph, arm, gripper, to_arm, to_fingers): to_arm takes joint targets
    (6, rad), to_fingers the RG2 opening (1, m)."""
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=TIME_STEP, contact_model="point",
                                                               discrete_contact_approximation="sap"),
                                           builder)
    parser = make_parser(plant)  # resolves package://hmlfd/ to models/
    table = parser.AddModels(url="package://hmlfd/objects/table.sdf")[0]
    arm = parser.AddModels(url="package://hmlfd/ur10/ur10.urdf")[0]
    gripper = parser.AddModels(url="package://hmlfd/rg2/rg2.sdf")[0]
    parser.AddModels(url="package://hmlfd/objects/cup.sdf")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("table", table))
    plant.WeldFrames(plant.GetFrameByName("table", table), plant.GetFrameByName("base_link", arm),
                     RigidTransform(RollPitchYaw(0, 0, np.pi), [0, 0, 0]))
    plant.WeldFrames(plant.GetFrameByName("tool0", arm), plant.GetFrameByName("rg2_base", gripper))
    for actuator in (plant.get_joint_actuator(i) for i in plant.GetJointActuatorIndices()):
        stiff = actuator.model_instance() == arm
        actuator.set_controller_gains(PdControllerGains(p=4000.0 if stiff else 200.0, d=200.0 if stiff else 20.0))
    plant.set_gravity_enabled(arm, False)  # our choice here: PD alone holds the arm
    plant.Finalize()
    to_arm = builder.AddNamedSystem("to_arm", StateInterpolatorWithDiscreteDerivative(6, TIME_STEP, True))
    builder.Connect(to_arm.get_output_port(), plant.get_desired_state_input_port(arm))
    to_fingers = builder.AddNamedSystem("to_fingers", MatrixGain(np.array([[0.5], [0.5], [0.0], [0.0]])))
    builder.Connect(to_fingers.get_output_port(), plant.get_desired_state_input_port(gripper))
    return plant, scene_graph, arm, gripper, to_arm, to_fingers


def add_controller(builder, plant, scene_graph, arm, gripper, to_arm, to_fingers, policy: Path) -> LearnedController:
    """The README's embedding snippet, as a function."""
    controller = builder.AddSystem(LearnedController(load_bundle(policy)))
    tcp = plant.GetFrameByName("tcp", gripper)
    for port, image in controller.add_cameras(builder, plant, scene_graph, tcp).items():
        builder.Connect(image, controller.GetInputPort(port))  # the cameras it was trained with
    builder.Connect(add_frame_pose(builder, plant, tcp), controller.GetInputPort("ee_pose"))
    builder.Connect(add_arm_joints(builder, plant, arm)[0], controller.GetInputPort("joints"))
    builder.Connect(add_gripper_opening(builder, plant, gripper), controller.GetInputPort("gripper"))
    builder.Connect(controller.GetOutputPort("joint_command"), to_arm.get_input_port())
    builder.Connect(controller.GetOutputPort("gripper_command"), to_fingers.get_input_port())
    return controller


def build_embedding_diagram(policy: Path, meshcat=None):
    builder = DiagramBuilder()
    plant, scene_graph, arm, gripper, to_arm, to_fingers = build_my_plant(builder)
    controller = add_controller(builder, plant, scene_graph, arm, gripper, to_arm, to_fingers, policy)
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    diagram = builder.Build()
    diagram.set_name("my_diagram_with_the_learned_controller")
    return diagram, plant, arm, gripper, to_arm, controller


def main(argv=None) -> int:
    p = ArgumentParser(prog="embed_controller.py", description=__doc__.split("\n\n")[0],
                       epilog="Example: embed_controller.py --policy runs/demo/policy --seconds 3 --json")
    p.add_argument("--policy", type=Path, required=True, help="policy bundle folder (train_policy.py --out)")
    p.add_argument("--seconds", type=float, default=3.0, help="simulated seconds (default 3)")
    p.add_argument("--html", type=Path, help="save a MeshCat HTML replay")
    add_meshcat_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    args = p.parse_args(argv)
    if not args.seconds > 0:
        raise HmlfdError(f"--seconds must be positive, got {args.seconds}")
    load_bundle(args.policy)  # a bad bundle fails here, in one line, before any MeshCat starts
    meshcat = meshcat_from_args(args, needed=args.html is not None)
    diagram, plant, arm, gripper, to_arm, learned = build_embedding_diagram(args.policy, meshcat)
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.SetPositions(plant_context, arm, HOME)
    plant.SetPositions(plant_context, gripper, [0.055, 0.055])
    plant.SetFreeBodyPose(plant_context, plant.GetBodyByName("cup"), RigidTransform([0.65, 0.0, 0.0]))
    to_arm.set_initial_position(to_arm.GetMyMutableContextFromRoot(context), HOME)
    simulator = Simulator(diagram, context)
    if meshcat is not None:
        meshcat.StartRecording()
    start = time.perf_counter()
    simulator.AdvanceTo(args.seconds)
    wall = time.perf_counter() - start
    controller_context = learned.GetMyContextFromRoot(context)
    steps = learned.samples_taken(context)
    command = learned.GetOutputPort("joint_command").Eval(controller_context)
    q = plant.GetPositions(plant_context, arm)
    print(f"{steps} controller steps in {args.seconds:.1f} s simulated ({wall:.1f} s wall); "
          f"the arm moved {np.abs(q - HOME).max():.3f} rad at most; last joint command {np.round(command, 3).tolist()}")
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
        args.html.write_text(meshcat.StaticHtml())
    if args.json:
        print_json({"controller_steps": steps, "sim_time": args.seconds, "wall_time": wall,
                    "joint_command": command.tolist(), "joints": q.tolist(),
                    "gripper_command": float(learned.GetOutputPort("gripper_command").Eval(controller_context)[0]),
                    "action_type": int(learned.GetOutputPort("action_type").Eval(controller_context)[0]),
                    "finite": bool(np.all(np.isfinite(command)) and np.all(np.isfinite(q)))})
    return 0


if __name__ == "__main__":
    run(main)
