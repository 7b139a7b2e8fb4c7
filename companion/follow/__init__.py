"""Line following: body-frame velocity and yaw-rate targets from the line errors."""

from companion.follow.controller import FollowController
from companion.follow.params import FollowParams

__all__ = ["FollowController", "FollowParams"]
