"""Which topics of a bag are the color images, the depth images, their CameraInfo and the poses.

Every image topic is classified by its message type and the encoding (or compressed format) of its first message:
color (``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8``, JPEG / PNG), depth (``16UC1``, ``32FC1``,
``compressedDepth``) or other. A choice the user did not make is taken when it is unambiguous:

- color: the one color topic; with several, topics that are not the main camera (infrared, fisheye, confidence, the
  Azure Kinect's ``rgb_to_depth``) are left out first; still several: an error listing them;
- depth: the one depth topic; with several, the ones nearest the color topic's namespace, then those registered to
  color by a driver's usual name (RealSense ``aligned_depth_to_color``, Azure Kinect ``depth_to_rgb``,
  ``depth_registered``); still several: an error;
- CameraInfo: ``<namespace>/camera_info`` beside the image topic (``/camera/color/image_raw[/compressed]`` ->
  ``/camera/color/camera_info``), else the one CameraInfo topic nearest the image's namespace.

Every error is one line: what is ambiguous or missing, the bag's image, CameraInfo and pose topics, and the options
that choose (``--color-topic``, ``--depth-topic``, ``--camera-info-topic``, ``--pose-topic``, ``--world-frame`` /
``--camera-frame``).
"""

from __future__ import annotations

import posixpath
from dataclasses import dataclass, field

from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.rosbag_messages import (
    CAMERA_INFO,
    COLOR_ENCODINGS,
    COMPRESSED_IMAGE,
    IMAGE,
    POSE_TYPES,
    TF_MESSAGE_TYPES,
)

SECONDARY_IMAGE_WORDS = ("infra", "infra1", "infra2", "ir", "fisheye", "confidence", "rgb_to_depth", "thermal")
"""Topic path components of images that are not the main color / depth camera."""
REGISTERED_DEPTH_WORDS = ("aligned_depth_to_color", "depth_to_rgb", "depth_registered", "registered")
"""Topic path components of depth that a driver registered to the color camera."""
TRANSPORT_SUFFIXES = ("compressed", "compressedDepth", "theora", "zstd")
"""``image_transport`` sub-topics."""
OPTIONS = (
    "--color-topic",
    "--depth-topic",
    "--camera-info-topic",
    "--pose-topic",
    "--world-frame / --camera-frame",
)


@dataclass
class BagTopics:
    """The bag's topics by role (``name -> message type``; images also with their first message's encoding)."""

    types: dict[str, str]
    """Every topic -> message type."""
    color: dict[str, str] = field(default_factory=dict)
    """Color image topics -> encoding / format."""
    depth: dict[str, str] = field(default_factory=dict)
    """Depth image topics -> encoding / format."""
    other_images: dict[str, str] = field(default_factory=dict)
    """Image topics of other encodings -> encoding."""
    camera_info: list[str] = field(default_factory=list)
    tf: list[str] = field(default_factory=list)
    poses: dict[str, str] = field(default_factory=dict)
    """Pose topics -> message type."""

    def listing(self) -> str:
        """The bag's image, CameraInfo and pose topics, for error messages."""

        def names(items: dict[str, str] | list[str]) -> str:
            if isinstance(items, dict):
                return ", ".join(f"{k} ({v})" for k, v in sorted(items.items())) or "none"
            return ", ".join(sorted(items)) or "none"

        parts = [
            f"color topics: {names(self.color)}",
            f"depth topics: {names(self.depth)}",
        ]
        if self.other_images:
            parts.append(f"other image topics: {names(self.other_images)}")
        parts += [
            f"CameraInfo topics: {names(self.camera_info)}",
            f"pose topics: {names(self.poses)}",
            f"TF topics: {names(self.tf)}",
        ]
        return "; ".join(parts)


def classify(types: dict[str, str], first_formats: dict[str, tuple[str, bool]]) -> BagTopics:
    """Sort the topics into roles.

    Args:
        types: Topic -> message type.
        first_formats: Image topic -> ``(encoding or compressed format of its first message, is depth)``.

    Returns:
        The topics by role.
    """
    topics = BagTopics(types=dict(types))
    for name, msgtype in sorted(types.items()):
        if msgtype in (IMAGE, COMPRESSED_IMAGE) and name in first_formats:
            fmt, is_depth = first_formats[name]
            if is_depth:
                topics.depth[name] = fmt
            elif msgtype == COMPRESSED_IMAGE or fmt in COLOR_ENCODINGS:
                topics.color[name] = fmt
            else:
                topics.other_images[name] = fmt
        elif msgtype == CAMERA_INFO:
            topics.camera_info.append(name)
        elif msgtype in TF_MESSAGE_TYPES:
            topics.tf.append(name)
        elif msgtype in POSE_TYPES:
            topics.poses[name] = msgtype
    return topics


def _parts(topic: str) -> list[str]:
    return [p for p in topic.split("/") if p]


def image_namespace(topic: str) -> str:
    """The camera namespace of an image topic: ``/camera/color/image_raw/compressed`` -> ``/camera/color``."""
    parts = _parts(topic)
    if parts and parts[-1] in TRANSPORT_SUFFIXES:
        parts = parts[:-1]
    return "/" + "/".join(parts[:-1]) if len(parts) > 1 else "/"


def _common_depth(a: str, b: str) -> int:
    n = 0
    for x, y in zip(_parts(a), _parts(b), strict=False):
        if x != y:
            break
        n += 1
    return n


def _secondary(topic: str) -> bool:
    return any(p.lower() in SECONDARY_IMAGE_WORDS for p in _parts(topic))


def _registered(topic: str) -> bool:
    return any(p.lower() in REGISTERED_DEPTH_WORDS for p in _parts(topic))


def _fail(bag: str, problem: str, topics: BagTopics) -> DatasetError:
    return DatasetError(f"{bag}: {problem}; {topics.listing()}; choose with {', '.join(OPTIONS)}")


def _check_given(
    bag: str, option: str, topic: str, allowed: dict[str, str] | list[str], what: str, t: BagTopics
) -> str:
    if topic not in t.types:
        raise _fail(bag, f"{option} {topic!r} is not a topic of this bag", t)
    if topic not in allowed:
        raise _fail(bag, f"{option} {topic!r} is a {t.types[topic]} topic, not {what}", t)
    return topic


def choose_color(bag: str, topics: BagTopics, given: str | None) -> str:
    """The color topic (``given``, or the unambiguous one).

    Raises:
        DatasetError: ``given`` is not a color topic of the bag; none or several candidates (one line listing them).
    """
    if given is not None:
        allowed = {**topics.color, **topics.other_images}
        return _check_given(bag, "--color-topic", given, allowed, "a color image", topics)
    candidates = sorted(topics.color)
    if len(candidates) > 1:
        main = [c for c in candidates if not _secondary(c)]
        candidates = main or candidates
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise _fail(bag, "no color image topic found", topics)
    raise _fail(bag, f"several color image topics ({', '.join(candidates)}): pass --color-topic", topics)


def choose_depth(bag: str, topics: BagTopics, given: str | None, color: str) -> str:
    """The depth topic (``given``, or the unambiguous one for ``color``).

    Raises:
        DatasetError: ``given`` is not a depth topic; none or several candidates.
    """
    if given is not None:
        return _check_given(bag, "--depth-topic", given, topics.depth, "a depth image", topics)
    candidates = sorted(topics.depth)
    if len(candidates) > 1:
        candidates = [c for c in candidates if not _secondary(c)] or candidates
    if len(candidates) > 1:
        best = max(_common_depth(c, color) for c in candidates)
        candidates = [c for c in candidates if _common_depth(c, color) == best]
    if len(candidates) > 1:
        candidates = [c for c in candidates if _registered(c)] or candidates
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise _fail(bag, "no depth image topic found (16UC1, 32FC1 or compressedDepth)", topics)
    raise _fail(bag, f"several depth image topics ({', '.join(candidates)}): pass --depth-topic", topics)


def find_camera_info(
    bag: str, topics: BagTopics, image: str, given: str | None, option: str, exclude: tuple[str, ...] = ()
) -> str | None:
    """The CameraInfo topic of ``image`` (None when the bag has none that fits).

    Args:
        bag: The bag, named in errors.
        topics: The bag's topics.
        image: The image topic.
        given: The user's choice, or None.
        option: The option that chooses it, named in errors.
        exclude: CameraInfo topics that belong to another camera (e.g. the color camera's, when looking for the
            depth camera's own), unless one sits beside ``image``.

    Raises:
        DatasetError: ``given`` is not a CameraInfo topic; several candidates and none beside the image.
    """
    if given is not None:
        return _check_given(bag, option, given, topics.camera_info, "a sensor_msgs/CameraInfo", topics)
    beside = posixpath.join(image_namespace(image), "camera_info")
    if beside in topics.camera_info:
        return beside
    pool = [c for c in topics.camera_info if c not in exclude]
    if not pool:
        return None
    best = max(_common_depth(c, image) for c in pool)
    candidates = [c for c in pool if _common_depth(c, image) == best]
    if len(candidates) == 1:
        return candidates[0]
    raise _fail(
        bag, f"several CameraInfo topics could describe {image} ({', '.join(candidates)}): pass {option}", topics
    )
