"""Camera geometry, the bottom layer of o2vmap: intrinsics, poses, rays, back-projection, depth inpainting.

The one home of these ideas: every reader, the field, the semantic layer, the mapper, the CLI and the agent tools
use the rules and functions here (:func:`check_pose`, :func:`check_intrinsics`) rather than their own. This
package imports only numpy, OpenCV and the standard library.
"""

from __future__ import annotations

from o2vmap.geometry.backproject import backproject_depth
from o2vmap.geometry.depth_holes import fill_depth_holes, valid_depth
from o2vmap.geometry.intrinsics import (
    FOCAL_RANGE,
    PRINCIPAL_POINT_MARGIN,
    Intrinsics,
    check_intrinsics,
    view_intrinsics,
)
from o2vmap.geometry.pose import (
    BOTTOM_ROW_TOLERANCE,
    NON_FINITE,
    RIGID_TOLERANCE,
    check_pose,
    check_vector3,
    look_at,
    pose_problem,
)
from o2vmap.geometry.rays import camera_rays, pixel_rays

__all__ = [
    "BOTTOM_ROW_TOLERANCE",
    "FOCAL_RANGE",
    "NON_FINITE",
    "PRINCIPAL_POINT_MARGIN",
    "RIGID_TOLERANCE",
    "Intrinsics",
    "backproject_depth",
    "camera_rays",
    "check_intrinsics",
    "check_pose",
    "check_vector3",
    "fill_depth_holes",
    "look_at",
    "pixel_rays",
    "pose_problem",
    "valid_depth",
    "view_intrinsics",
]
