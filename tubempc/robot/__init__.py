"""The robot: plant with slip, error model (32)-(33), input maps, the input set U, references, slip.

Submodules: :mod:`~tubempc.robot.model` (plant), :mod:`~tubempc.robot.error` (tracking error,
``A_k``, ``B``, input maps), :mod:`~tubempc.robot.inputs` (``U_k``),
:mod:`~tubempc.robot.trajectories` (references), :mod:`~tubempc.robot.slip` (slip profiles).
"""

from tubempc.robot.error import (
    A_matrix,
    A_vertices,
    B_matrix,
    error_dynamics,
    reference_velocity,
    tracking_error,
    tracks_from_u,
    u_from_tracks,
    wrap_angle,
)
from tubempc.robot.inputs import (
    design_input_set,
    design_input_set_arrays,
    input_set,
    input_set_arrays,
    input_set_normals,
    input_set_offsets,
)
from tubempc.robot.model import (
    RobotParams,
    body_velocity,
    clip_tracks,
    kinematics,
    plant_step,
    unicycle_arc,
)
from tubempc.robot.slip import SlipProfile, measure
from tubempc.robot.trajectories import Reference, agriculture, challenging, from_csv

__all__ = [
    "RobotParams",
    "body_velocity",
    "kinematics",
    "plant_step",
    "clip_tracks",
    "unicycle_arc",
    "wrap_angle",
    "tracking_error",
    "error_dynamics",
    "reference_velocity",
    "A_matrix",
    "B_matrix",
    "A_vertices",
    "tracks_from_u",
    "u_from_tracks",
    "input_set",
    "input_set_arrays",
    "input_set_normals",
    "input_set_offsets",
    "design_input_set",
    "design_input_set_arrays",
    "Reference",
    "challenging",
    "agriculture",
    "from_csv",
    "SlipProfile",
    "measure",
]
