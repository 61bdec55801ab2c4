"""The robot's description: one file the model, the virtual tank and the tracker read.

* :class:`RobotDescription` -- links, outline, springs, CPG and the tracked point;
  :func:`default_robot` is the paper's robot (``chen2021.yaml``, shipped);
* :class:`GenericBody` -- a recording of something else: its length (and width);
* :func:`robot_for_sidecar` -- which of them a trial shows (sidecar ``robot`` or
  ``body_length_m``, a ``robot.yaml`` beside the videos, else the default);
* :func:`link_outlines` -- each link's outline polygon in its own frame (the pose fit's
  chain).

See docs/robot.md.
"""

from pipeline.robot.description import (
    DEFAULT_ROBOT_FILE,
    ROBOT_FILE_NAME,
    GenericBody,
    Outline,
    RobotDescription,
    TrackedPoint,
    default_robot,
)
from pipeline.robot.outlines import link_outlines
from pipeline.robot.resolve import (
    BodySize,
    body_size,
    folder_params,
    require_robot,
    robot_for_sidecar,
)

__all__ = ["DEFAULT_ROBOT_FILE", "ROBOT_FILE_NAME", "BodySize", "GenericBody", "Outline",
           "RobotDescription", "TrackedPoint", "body_size", "default_robot", "folder_params",
           "link_outlines", "require_robot", "robot_for_sidecar"]  # fmt: skip
