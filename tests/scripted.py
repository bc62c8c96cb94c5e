"""Scripted joint-space motions of the station's FR3, for the physics tests.

IK here uses Drake's InverseKinematics on the station's own plant (a test may know the truth).
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.solvers import Solve
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from dishwash.world.fr3 import FR3_JOINTS


def solve_tcp_ik(station, X_WT: RigidTransform, q_seed, angle_tol=0.05, pos_tol=0.003):
    """Arm configuration putting the hand's `tcp` frame at X_WT (other joints at default)."""
    plant = station.plant()
    ik = InverseKinematics(plant)
    tcp = plant.GetFrameByName("tcp")
    ik.AddPositionConstraint(tcp, [0, 0, 0], plant.world_frame(),
                             X_WT.translation() - pos_tol, X_WT.translation() + pos_tol)
    ik.AddOrientationConstraint(tcp, RotationMatrix(), plant.world_frame(), X_WT.rotation(),
                                angle_tol)
    prog = ik.get_mutable_prog()
    q = ik.q()
    fr3 = plant.GetModelInstanceByName("fr3")
    default = plant.GetPositions(plant.CreateDefaultContext())
    arm = [plant.GetJointByName(n, fr3).position_start() for n in FR3_JOINTS]
    for i in range(plant.num_positions()):
        if i not in arm:
            prog.AddBoundingBoxConstraint(default[i], default[i], q[i])
    guess = default.copy()
    guess[arm] = q_seed
    prog.AddQuadraticErrorCost(np.eye(7), np.asarray(q_seed), q[arm])
    result = Solve(prog, guess)
    if not result.is_success():
        raise RuntimeError(f"IK failed for {X_WT}")
    return result.GetSolution(q)[arm]


def rim_grasp(bowl_pose: RigidTransform, spec, toward_xy, depth=0.012) -> RigidTransform:
    """TCP pose pinching an upright bowl's rim at the point facing `toward_xy`: the pads lie
    parallel to the (flared) wall, approaching down along it, closing across it."""
    c = bowl_pose.translation()
    u = np.asarray(toward_xy, float) - c[:2]
    u = np.array([*u / np.linalg.norm(u), 0.0])
    r_base = spec.radius * (spec.base_ratio if spec.kind == "bowl" else 0.95)
    slope = np.arctan2(spec.radius - r_base, spec.height)
    up = np.array([0.0, 0.0, 1.0])
    down_wall = -np.sin(slope) * u - np.cos(slope) * up
    across = np.cos(slope) * u - np.sin(slope) * up
    rim = c + (spec.radius - spec.wall / 2) * u + spec.height * up
    p = rim + depth * down_wall
    return RigidTransform(RotationMatrix(np.column_stack([np.cross(across, down_wall), across,
                                                          down_wall])), p)


def key_pose_trajectory(times, qs) -> PiecewisePolynomial:
    """Cubic segments between key configurations, at rest at every key."""
    return PiecewisePolynomial.CubicHermite(times, np.column_stack(qs),
                                            np.zeros((len(qs[0]), len(qs))))


def add_joint_script(builder: DiagramBuilder, station, times, qs, hand_times, openings,
                     force=40.0):
    """Drives the station through the key configurations (times, qs), each segment a cubic
    that starts and ends at rest, and the hand along (hand_times, openings) linearly."""
    q_traj = key_pose_trajectory(times, qs)
    q_src = builder.AddNamedSystem("q_script", TrajectorySource(q_traj))
    builder.Connect(q_src.get_output_port(), station.GetInputPort("fr3.position"))
    v_src = builder.AddNamedSystem("v_script", TrajectorySource(q_traj.derivative(1)))
    builder.Connect(v_src.get_output_port(), station.GetInputPort("fr3.velocity"))
    h_traj = PiecewisePolynomial.FirstOrderHold(hand_times, np.atleast_2d(openings))
    h_src = builder.AddNamedSystem("hand_script", TrajectorySource(h_traj))
    builder.Connect(h_src.get_output_port(), station.GetInputPort("hand.position"))
    f_traj = PiecewisePolynomial.ZeroOrderHold([0.0, times[-1]], np.array([[force, force]]))
    f_src = builder.AddNamedSystem("force_script", TrajectorySource(f_traj))
    builder.Connect(f_src.get_output_port(), station.GetInputPort("hand.force_limit"))
