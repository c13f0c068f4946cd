"""Names and numbers shared by every part of PixelAI (NAO V5 left arm, facts.md)."""

JOINT_NAMES = ("LShoulderPitch", "LShoulderRoll", "LElbowYaw", "LElbowRoll")
"""The four joints PixelAI infers and moves, in the order of the columns of mu."""

IMAGE_SHAPE = (56, 80)
"""(height, width) of every observation and prediction."""

JOINT_LIMITS = {
    "HeadYaw": (-2.08567, 2.08567),
    "HeadPitch": (-0.671952, 0.514872),
    "LShoulderPitch": (-2.08567, 2.08567),
    "LShoulderRoll": (-0.314159, 1.32645),
    "LElbowYaw": (-2.08567, 2.08567),
    "LElbowRoll": (-1.54462, -0.0349066),
    "LWristYaw": (-1.82387, 1.82387),
}
"""Joint limits in radians (lower, upper)."""

HEAD_POSE = {"HeadYaw": 0.27, "HeadPitch": 0.224}
"""The head is held still at these angles (rad) in every experiment of the paper."""

NAO_GAUSSIAN_MEAN = (0.54229, -0.003462, 0.13411, -0.70217)
NAO_GAUSSIAN_COV = (
    (0.050062, 0.00095577, -0.032146, 0.019201),
    (0.00095577, 0.064716, -0.010503, -0.033696),
    (-0.032146, -0.010503, 0.23758, 0.056257),
    (0.019201, -0.033696, 0.056257, 0.14883),
)
"""The authors' Gaussian over the four joints (rad), fitted to their operator set."""
