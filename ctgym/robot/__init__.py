"""The robotic sample holder: a Franka Panda in a MuJoCo model of the CT cell.

``RobotCell(config)`` solves acquisition poses (mink IK with roll and seed search, beam and
collision checks), plans and times moves (straight joint paths, OMPL RRTConnect, ruckig), and
draws hardware failures and pose errors. ``reachability_map`` tabulates which HEALPix viewing
directions the arm can reach; ``PoseTable`` holds one IK solution per scout and loop pixel and
roll, which episodes take their poses from (``robot.pose_table``, ``ctgym.robot.table``).
"""

from ctgym.robot.cell import RobotCell
from ctgym.robot.ik import PoseCheck, PoseSolution, PoseSolver
from ctgym.robot.motion import MotionPlanner, MoveResult
from ctgym.robot.reachability import ReachabilityMap, reachability_map, write_reachability
from ctgym.robot.scene import HOME_Q, JOINT_LIMITS, LAB_TO_WORLD, Scene, SceneParams, build_scene
from ctgym.robot.table import PoseTable

__all__ = [
    "HOME_Q",
    "JOINT_LIMITS",
    "LAB_TO_WORLD",
    "MotionPlanner",
    "MoveResult",
    "PoseCheck",
    "PoseSolution",
    "PoseSolver",
    "PoseTable",
    "ReachabilityMap",
    "RobotCell",
    "Scene",
    "SceneParams",
    "build_scene",
    "reachability_map",
    "write_reachability",
]
