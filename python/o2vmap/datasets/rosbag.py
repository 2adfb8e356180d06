"""ROS 1 and ROS 2 bags as a dataset: read with ``rosbags`` (pure Python, no ROS install; the ``ros`` extra).

Accepted paths: a ROS 1 ``.bag`` file, a ROS 2 bag folder (``metadata.yaml`` with ``.db3`` sqlite3 or ``.mcap``
storage), or a bare ``.db3`` / ``.mcap`` file. Message definitions come from the bag; bags without them use the ROS 1
Noetic or ROS 2 Humble typestore.

What is read (see :mod:`o2vmap.datasets.rosbag_topics` for how topics are chosen and
:mod:`o2vmap.datasets.rosbag_messages` for the encodings):

- frames: one per color image (``sensor_msgs/Image`` or ``CompressedImage``), ordered by header stamp; its depth is
  the depth image nearest in stamp within ``sync_tolerance`` (20 ms by default), else the frame is skipped;
- intrinsics: the color camera's ``CameraInfo`` (plumb_bob / rational_polynomial distortion is undistorted,
  keeping ``K``; other models are refused);
- depth not registered to color (another frame_id or other intrinsics) is registered through the depth camera's own
  ``CameraInfo`` and the TF from the depth to the color camera
  (:func:`o2vmap.datasets.depth_registration.register_depth`);
- poses: ``T_world_camera`` at each color stamp, where the camera frame is the color images' ``frame_id`` (their
  optical frame, x right, y down, z forward: the OpenCV convention, REP 103) or ``camera_frame``. From ``/tf`` +
  ``/tf_static`` (the chain from ``world_frame``, by default the root of the camera's tree, interpolated per edge:
  linear translation, slerp rotation), or from a ``PoseStamped`` / ``PoseWithCovarianceStamped`` /
  ``TransformStamped`` / ``Odometry`` topic (its ``header.frame_id`` -> its ``child_frame_id``, or ``pose_frame``,
  or the camera frame for the types that name none), composed with the TF from that body to the camera (e.g. a
  static camera-to-body transform). Without ``pose_topic``: the TF when it moves the camera, else the bag's one pose
  topic, else a static TF chain. A frame whose stamp lies outside the buffer's range of any edge is skipped, never
  given a stale pose; the skipped frames are counted in the log and in ``dataset.skipped``.

Streaming: building the dataset reads the bag once (image headers are parsed from the serialized bytes, no image is
decoded or kept); a frame's two messages are read when the frame is accessed, by one forward cursor over the bag (an
access behind it restarts it there), which keeps only the few messages of the next ``lookahead`` frames that it passes.
Memory stays bounded by a few frames, whatever the bag's length.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, overload

import numpy as np

from o2vmap.datasets.base import Dataset, FrameRecord, Skipped
from o2vmap.datasets.depth_registration import register_depth
from o2vmap.datasets.distortion import check_distortion, undistort
from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.frame import Frame
from o2vmap.datasets.rosbag_messages import (
    COMPRESSED_IMAGE,
    IMAGE,
    CameraModel,
    camera_model,
    clean_frame,
    decode_color,
    decode_depth,
    depth_kind,
    header_of,
    pose_sample,
    transform_of,
)
from o2vmap.datasets.rosbag_sync import DEFAULT_SYNC_TOLERANCE, check_tolerance, pair_nearest
from o2vmap.datasets.rosbag_tf import Edge, TransformBuffer, make_edge
from o2vmap.datasets.rosbag_topics import BagTopics, choose_color, choose_depth, classify, find_camera_info
from o2vmap.geometry import Intrinsics

FORMAT = "rosbag"
DEFAULT_LOOKAHEAD = 4
"""Frames ahead whose messages the cursor keeps when it passes them (bag messages are in receive order, which can
put a frame's depth after the next frame's color)."""
STATIC_TF_TOPICS = ("/tf_static", "tf_static")
_LOG = logging.getLogger(__name__)


def is_rosbag(path: Path) -> bool:
    """Whether ``path`` is a ROS 1 ``.bag``, a ROS 2 bag folder (``metadata.yaml``) or a ``.db3`` / ``.mcap`` file."""
    p = Path(path)
    if p.is_file():
        return p.suffix.lower() in (".bag", ".db3", ".mcap")
    return p.is_dir() and (p / "metadata.yaml").is_file()


@dataclass(frozen=True)
class MessageKey:
    """Where one message is: its connection, receive time (ns) and rank among that connection's messages then."""

    connection: int
    time: int
    ordinal: int


@dataclass(frozen=True)
class BagFrameRecord(FrameRecord):
    """A frame of a bag: ``color`` and ``depth`` name the bag; the keys locate the two messages."""

    color_key: MessageKey | None = None
    depth_key: MessageKey | None = None
    color_from_depth: np.ndarray | None = None
    """``T_color_depth`` (4, 4) when the depth needs registering, else None."""


@dataclass(frozen=True)
class _Camera:
    """How a frame's images are decoded."""

    color_type: str
    depth_type: str
    color: CameraModel
    color_coefficients: tuple[float, ...] | None
    depth: CameraModel | None
    """The depth camera when the depth is not registered to color (else None)."""
    depth_coefficients: tuple[float, ...] | None
    depth_unit: float


def _open_reader(path: Path) -> Any:
    """An open ``rosbags.highlevel.AnyReader`` on the bag (DatasetError for an unreadable bag)."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise DatasetError(f"{path}: reading ROS bags needs the rosbags package (pip install 'o2vmap[ros]')") from None
    ros1 = Path(path).suffix.lower() == ".bag"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    reader = AnyReader([Path(path)], default_typestore=store)
    try:
        reader.open()
    except (AnyReaderError, KeyError, ValueError, OSError) as exc:
        raise DatasetError(f"{path}: cannot read the bag: {exc}") from None
    return reader


class _Cursor:
    """A forward cursor over the color and depth messages of an open bag (opened on first use)."""

    def __init__(self, path: Path, connection_ids: Sequence[int]) -> None:
        self.path = path
        self.connection_ids = tuple(connection_ids)
        self.reader: Any = None
        self.generator: Iterator[tuple[Any, int, bytes]] | None = None
        self.time = -1
        self.counts: dict[int, int] = {}
        self.buffer: dict[MessageKey, bytes] = {}

    def _restart(self, start: int) -> None:
        if self.reader is None:
            self.reader = _open_reader(self.path)
        connections = [c for c in self.reader.connections if c.id in self.connection_ids]
        self.generator = iter(self.reader.messages(connections=connections, start=start))
        self.time, self.counts = start - 1, {}

    def _passed(self, key: MessageKey) -> bool:
        if self.generator is None or key.time < self.time:
            return True
        return key.time == self.time and self.counts.get(key.connection, 0) > key.ordinal

    def get(self, keys: Sequence[MessageKey], upcoming: set[MessageKey]) -> dict[MessageKey, bytes]:
        """The raw bytes of ``keys``; passed messages in ``upcoming`` are kept for later calls."""
        out = {k: self.buffer.pop(k) for k in keys if k in self.buffer}
        missing = {k for k in keys if k not in out}
        if missing:
            if any(self._passed(k) for k in missing):
                self._restart(min(k.time for k in missing))
            assert self.generator is not None
            for connection, time, raw in self.generator:
                if time != self.time:
                    self.time, self.counts = time, {}
                ordinal = self.counts.get(connection.id, 0)
                self.counts[connection.id] = ordinal + 1
                key = MessageKey(connection.id, time, ordinal)
                if key in missing:
                    out[key] = raw
                    missing.discard(key)
                    if not missing:
                        break
                elif key in upcoming:
                    self.buffer[key] = raw
            if missing:
                raise DatasetError(f"{self.path}: messages vanished from the bag since it was indexed ({missing})")
        self.buffer = {k: v for k, v in self.buffer.items() if k in upcoming}
        return out

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        """Deserialize with the open reader's typestore."""
        return self.reader.deserialize(raw, msgtype)

    def close(self) -> None:
        """Close the bag."""
        if self.reader is not None:
            self.generator = None
            self.reader.close()
            self.reader = None
        self.buffer = {}


class RosbagDataset(Dataset):
    """A :class:`~o2vmap.datasets.base.Dataset` whose frames are messages of a bag, read when accessed.

    ``close()`` closes the bag (it reopens on the next access); a dataset is picklable (the open bag is not carried).
    """

    def __init__(
        self,
        root: Path,
        intrinsics: Intrinsics,
        records: Sequence[BagFrameRecord],
        camera: _Camera,
        connection_ids: Sequence[int],
        *,
        skipped: Sequence[Skipped],
        notes: Sequence[str],
        topics: dict[str, str],
        lookahead: int = DEFAULT_LOOKAHEAD,
    ) -> None:
        """Build the dataset (``read_rosbag`` calls this)."""
        super().__init__(root, FORMAT, intrinsics, records, depth_scale=camera.depth_unit, skipped=skipped, notes=notes)
        self.camera = camera
        self.topics = dict(topics)
        """The topics read: ``{"color": ..., "depth": ..., "camera_info": ..., "poses": ...}``."""
        self.lookahead = int(lookahead)
        self._cursor = _Cursor(Path(root), connection_ids)

    @overload
    def __getitem__(self, item: int) -> Frame: ...

    @overload
    def __getitem__(self, item: slice) -> Dataset: ...

    def __getitem__(self, item: int | slice) -> Frame | Dataset:
        """A frame by position (its messages read now), or a sliced view sharing the open bag."""
        if isinstance(item, (int, np.integer)):
            n = len(self._records)
            i = int(item)
            if i < -n or i >= n:
                raise IndexError(f"frame position {i} out of range for a dataset of {n} frames")
            return self._load_at(i % n)
        return super().__getitem__(item)

    def __iter__(self) -> Iterator[Frame]:
        """Iterate over frames in order, streaming through the bag."""
        for i in range(len(self._records)):
            yield self._load_at(i)

    def __getstate__(self) -> dict[str, Any]:
        """Pickle without the open bag."""
        state = dict(self.__dict__)
        state["_cursor"] = _Cursor(self._cursor.path, self._cursor.connection_ids)
        return state

    def close(self) -> None:
        """Close the bag file (reopened on the next frame access)."""
        self._cursor.close()

    def _load(self, record: FrameRecord) -> Frame:
        return self._decode(record, set())

    def _load_at(self, i: int) -> Frame:
        upcoming: set[MessageKey] = set()
        for later in self._records[i + 1 : i + 1 + self.lookahead]:
            upcoming.update(k for k in (later.color_key, later.depth_key) if k is not None)  # type: ignore[attr-defined]
        return self._decode(self._records[i], upcoming)

    def _decode(self, record: FrameRecord, upcoming: set[MessageKey]) -> Frame:
        assert isinstance(record, BagFrameRecord) and record.color_key and record.depth_key
        cam = self.camera
        raws = self._cursor.get([record.color_key, record.depth_key], upcoming)
        where = f"{self.root}: {self.topics['color']} at {record.timestamp:.6f} s"
        try:
            rgb = decode_color(self._cursor.deserialize(raws[record.color_key], cam.color_type), cam.color_type, where)
            depth_where = f"{self.root}: {self.topics['depth']} paired with {record.timestamp:.6f} s"
            depth_msg = self._cursor.deserialize(raws[record.depth_key], cam.depth_type)
            depth = decode_depth(depth_msg, cam.depth_type, depth_where, cam.depth_unit)
        except DatasetError:
            raise
        except Exception as exc:  # a message rosbags cannot deserialize
            raise DatasetError(f"{where}: cannot decode the frame's messages: {exc}") from None
        k = cam.color.intrinsics
        if rgb.shape[:2] != (k.height, k.width):
            raise DatasetError(
                f"{where}: image is {rgb.shape[1]}x{rgb.shape[0]} but its CameraInfo says {k.width}x{k.height}"
            )
        if cam.color_coefficients is not None:
            rgb = undistort(rgb, k, cam.color_coefficients, depth=False)
        if cam.depth is None:
            if depth.shape != (k.height, k.width):
                raise DatasetError(
                    f"{depth_where}: registered depth is {depth.shape[1]}x{depth.shape[0]}, the color image"
                    f" {k.width}x{k.height}"
                )
            if cam.color_coefficients is not None:
                depth = undistort(depth, k, cam.color_coefficients, depth=True)
        else:
            kd = cam.depth.intrinsics
            if depth.shape != (kd.height, kd.width):
                raise DatasetError(
                    f"{depth_where}: depth is {depth.shape[1]}x{depth.shape[0]} but its CameraInfo says"
                    f" {kd.width}x{kd.height}"
                )
            if cam.depth_coefficients is not None:
                depth = undistort(depth, kd, cam.depth_coefficients, depth=True)
            assert record.color_from_depth is not None
            depth = register_depth(depth, kd, k, record.color_from_depth)
        return Frame(
            rgb=rgb,
            depth=depth,
            pose=record.pose.copy(),
            intrinsics=self.intrinsics,
            index=record.index,
            timestamp=record.timestamp,
        )


@dataclass
class _Stream:
    """Index of one image topic: stamps (ns), keys and the first message's frame."""

    stamps: list[int]
    keys: list[MessageKey]
    frame_id: str = ""
    zero_stamps: int = 0


def read_rosbag(
    path: Path | str,
    *,
    color_topic: str | None = None,
    depth_topic: str | None = None,
    camera_info_topic: str | None = None,
    depth_camera_info_topic: str | None = None,
    pose_topic: str | None = None,
    world_frame: str | None = None,
    camera_frame: str | None = None,
    pose_frame: str | None = None,
    sync_tolerance: float = DEFAULT_SYNC_TOLERANCE,
    max_pose_gap: float | None = None,
    depth_unit: float = 1000.0,
    intrinsics: Intrinsics | None = None,
    lookahead: int = DEFAULT_LOOKAHEAD,
) -> RosbagDataset:
    """Open a ROS 1 or ROS 2 bag as an RGB-D dataset (see the module docstring for what is read and how).

    Args:
        path: ``.bag`` file, ROS 2 bag folder, or ``.db3`` / ``.mcap`` file.
        color_topic: Color image topic (detected when None).
        depth_topic: Depth image topic (detected when None).
        camera_info_topic: The color camera's ``CameraInfo`` topic (detected when None).
        depth_camera_info_topic: The depth camera's ``CameraInfo`` (needed only when depth is not registered).
        pose_topic: A pose topic to use instead of the TF (``PoseStamped``, ``PoseWithCovarianceStamped``,
            ``TransformStamped`` or ``Odometry``).
        world_frame: The frame poses are expressed in (default: the root of the camera's TF tree, or the pose
            topic's ``header.frame_id``).
        camera_frame: The color camera's optical frame (default: the color images' ``frame_id``).
        pose_frame: The frame a ``PoseStamped`` / ``PoseWithCovarianceStamped`` topic's poses describe (default:
            the camera frame); ``TransformStamped`` and ``Odometry`` name theirs in ``child_frame_id``.
        sync_tolerance: Largest color-depth stamp difference of a frame, seconds.
        max_pose_gap: Seconds; a frame whose stamp falls in a longer gap between two samples of a pose edge is
            skipped (None: interpolate across any gap inside the buffer's range).
        depth_unit: Units per metre of 16-bit depth (1000: millimetres, the ROS convention).
        intrinsics: Color intrinsics to use when the bag has no ``CameraInfo`` (no undistortion then).
        lookahead: Frames ahead whose passed messages the reading cursor keeps.

    Returns:
        The dataset (``topics`` says which topics were read; ``skipped`` lists the frames left out and why).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        DatasetError: An unreadable bag, an ambiguous or missing topic, no poses, unsupported encodings (the message
            lists the bag's topics and the options that choose).
        ValueError: A bad option value (names it).
    """
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"bag not found: {root}")
    if not is_rosbag(root):
        raise DatasetError(
            f"{root}: not a ROS bag (expected a .bag, .db3 or .mcap file or a folder with metadata.yaml)"
        )
    tolerance = check_tolerance(sync_tolerance)
    if max_pose_gap is not None and not (np.isfinite(max_pose_gap) and max_pose_gap > 0):
        raise ValueError(f"max_pose_gap: expected seconds > 0 or None, got {max_pose_gap!r}")
    if not (np.isfinite(depth_unit) and depth_unit > 0):
        raise ValueError(f"depth_unit: expected units per metre > 0, got {depth_unit!r}")
    if int(lookahead) < 0:
        raise ValueError(f"lookahead: expected >= 0, got {lookahead!r}")
    options = {
        "color_topic": color_topic,
        "depth_topic": depth_topic,
        "camera_info_topic": camera_info_topic,
        "depth_camera_info_topic": depth_camera_info_topic,
        "pose_topic": pose_topic,
        "world_frame": world_frame,
        "camera_frame": camera_frame,
        "pose_frame": pose_frame,
        "sync_tolerance": tolerance,
        "max_pose_gap": None if max_pose_gap is None else float(max_pose_gap),
        "depth_unit": float(depth_unit),
        "intrinsics": intrinsics,
        "lookahead": int(lookahead),
    }
    reader = _open_reader(root)
    try:
        return _index(reader, root, options)
    finally:
        reader.close()


def _first_formats(reader: Any, infos: dict[str, Any]) -> dict[str, tuple[str, bool, tuple[int, int]]]:
    """Image topic -> (encoding / format of its first message, whether it is depth, its ``(width, height)``)."""
    out: dict[str, tuple[str, bool, tuple[int, int]]] = {}
    for name, info in infos.items():
        if info.msgtype not in (IMAGE, COMPRESSED_IMAGE) or not info.connections or not info.msgcount:
            continue
        messages = reader.messages(connections=info.connections)
        try:
            _, _, raw = next(messages)
            msg = reader.deserialize(raw, info.msgtype)
            kind = depth_kind(msg, info.msgtype)
            fmt = str(msg.encoding if info.msgtype == IMAGE else msg.format)
            if kind is not None and fmt == "mono16" and "depth" not in name.lower():
                kind = None  # a 16-bit infrared camera, not depth
            if info.msgtype == IMAGE:
                size = (int(msg.width), int(msg.height))
            else:
                where = f"{name} (first message)"
                image = decode_depth(msg, info.msgtype, where) if kind else decode_color(msg, info.msgtype, where)
                size = (int(image.shape[1]), int(image.shape[0]))
        except StopIteration:
            continue
        except Exception as exc:  # noqa: BLE001 - an undecodable topic is listed, not fatal
            out[name] = (f"undecodable: {exc}", False, (0, 0))
            continue
        finally:
            messages.close()
        out[name] = (fmt, kind is not None, size)
    return out


def _index(reader: Any, root: Path, options: dict[str, Any]) -> RosbagDataset:
    """Choose topics, read the bag once (headers, CameraInfo, TF, poses) and build the dataset."""
    bag = str(root)
    infos = reader.topics
    types = {name: str(info.msgtype) for name, info in infos.items()}
    firsts = _first_formats(reader, infos)
    topics = classify(types, {name: (fmt, is_depth) for name, (fmt, is_depth, _) in firsts.items()})
    color_topic = choose_color(bag, topics, options["color_topic"])
    depth_topic = choose_depth(bag, topics, options["depth_topic"], color_topic)
    if depth_topic == color_topic:
        raise DatasetError(f"{bag}: --color-topic and --depth-topic are the same topic {color_topic}")
    color_info = find_camera_info(bag, topics, color_topic, options["camera_info_topic"], "--camera-info-topic")
    try:
        depth_info = find_camera_info(
            bag,
            topics,
            depth_topic,
            options["depth_camera_info_topic"],
            "--depth-camera-info-topic",
            exclude=(color_info,) if color_info else (),
        )
    except DatasetError:
        if options["depth_camera_info_topic"] is not None:
            raise
        depth_info = None  # ambiguous: needed only if the depth is not registered (then that error says so)
    pose_topic = options["pose_topic"]
    if pose_topic is not None and pose_topic not in topics.poses:
        what = f"a {types[pose_topic]} topic" if pose_topic in types else "not a topic of this bag"
        raise DatasetError(
            f"{bag}: --pose-topic {pose_topic!r} is {what}, not PoseStamped, PoseWithCovarianceStamped,"
            f" TransformStamped or Odometry; {topics.listing()}"
        )
    streams = {color_topic: _Stream([], []), depth_topic: _Stream([], [])}
    infos_read: dict[str, Any] = {}
    changed_info: set[str] = set()
    tf = TransformBuffer()
    pose_samples: dict[str, list[tuple[int, str, str, np.ndarray, np.ndarray]]] = {p: [] for p in topics.poses}
    wanted = [color_topic, depth_topic, *[t for t in (color_info, depth_info) if t], *topics.tf, *topics.poses]
    connections = [c for t in dict.fromkeys(wanted) for c in infos[t].connections]
    ros2 = bool(reader.is2)
    time, counts = -1, {}  # per-connection rank of messages with the same receive time
    try:
        for connection, stamp_log, raw in reader.messages(connections=connections):
            topic = connection.topic
            if stamp_log != time:
                time, counts = stamp_log, {}
            ordinal = counts.get(connection.id, 0)
            counts[connection.id] = ordinal + 1
            if topic in streams:
                stream = streams[topic]
                stamp, frame = header_of(raw, ros2)
                if stamp == 0:
                    stream.zero_stamps += 1
                    stamp = stamp_log
                if not stream.keys:
                    stream.frame_id = clean_frame(frame)
                stream.stamps.append(stamp)
                stream.keys.append(MessageKey(connection.id, stamp_log, ordinal))
            if topic in (color_info, depth_info):
                msg = reader.deserialize(raw, connection.msgtype)
                if topic not in infos_read:
                    infos_read[topic] = msg
                elif topic not in changed_info and _info_changed(infos_read[topic], msg):
                    changed_info.add(topic)
            elif topic in topics.tf:
                static = topic in STATIC_TF_TOPICS
                for tr in reader.deserialize(raw, connection.msgtype).transforms:
                    t, q = transform_of(tr.transform.translation, tr.transform.rotation)
                    stamp = int(tr.header.stamp.sec) * 1_000_000_000 + int(tr.header.stamp.nanosec)
                    parent, child = clean_frame(tr.header.frame_id), clean_frame(tr.child_frame_id)
                    tf.add(parent, child, stamp, t, q, static, topic)
            elif topic in pose_samples:
                pose_samples[topic].append(pose_sample(reader.deserialize(raw, connection.msgtype), connection.msgtype))
    except DatasetError as exc:
        raise DatasetError(f"{bag}: {exc}") from None
    except Exception as exc:
        raise DatasetError(f"{bag}: cannot read the bag's messages: {type(exc).__name__}: {exc}") from None
    notes = list(tf.notes)
    for topic, stream in streams.items():
        if not stream.keys:
            raise DatasetError(f"{bag}: topic {topic} has no messages")
        if stream.zero_stamps:
            notes.append(f"{topic}: {stream.zero_stamps} messages have a zero header stamp; their receive time is used")
    notes += [f"{t}: CameraInfo changes during the bag; the first one is used" for t in sorted(changed_info)]
    color_stream, depth_stream = streams[color_topic], streams[depth_topic]
    color_type, depth_type = types[color_topic], types[depth_topic]
    color_model = _color_model(bag, topics, color_topic, color_info, infos_read, options["intrinsics"], color_stream)
    color_size = firsts[color_topic][2]
    k = color_model.intrinsics
    if color_size != (k.width, k.height):
        raise DatasetError(
            f"{bag}: {color_topic} images are {color_size[0]}x{color_size[1]} but"
            f" {color_info or 'the intrinsics'} describe {k.width}x{k.height}"
        )
    camera_frame = clean_frame(options["camera_frame"] or color_stream.frame_id or color_model.frame_id)
    color_coeffs = check_distortion(color_model.distortion_model, color_model.coefficients, f"{bag}: {color_info}")
    if color_coeffs is not None:
        notes.append(f"{color_topic}: {color_model.distortion_model} distortion {list(color_coeffs)} undistorted")
    # frames in stamp order; their depth, pose and registration
    order = np.argsort(np.asarray(color_stream.stamps, np.int64), kind="stable")
    color_stamps = np.asarray(color_stream.stamps, np.int64)[order]
    depth_stamps = np.asarray(depth_stream.stamps, np.int64)
    pair, pair_dt = pair_nearest(color_stamps, depth_stamps, options["sync_tolerance"])
    world, lookup, pose_source = _poses(bag, topics, tf, pose_samples, options, camera_frame, color_stamps)
    notes.append(f"poses: {pose_source}")
    depth_model, depth_coeffs, color_from_depth = _depth_geometry(
        bag,
        tf,
        color_model,
        camera_frame,
        (depth_topic, depth_info, firsts[depth_topic][2]),
        infos_read,
        depth_stream,
        depth_stamps,
        pair,
    )
    if depth_model is not None:
        notes.append(f"{depth_topic}: registered to {color_topic} through {depth_info} and the TF")
    skipped: list[Skipped] = []
    records: list[BagFrameRecord] = []
    no_depth = no_pose = 0
    for n, i in enumerate(order):
        stamp = int(color_stamps[n])
        source = f"{bag}:{color_topic}@{stamp / 1e9:.6f}"
        if pair[n] < 0:
            no_depth += 1
            reason = f"no {depth_topic} image within {options['sync_tolerance'] * 1e3:g} ms"
            skipped.append(Skipped(source, f"{reason} (nearest {pair_dt[n] * 1e3:.1f} ms away)"))
            continue
        if not lookup.valid[n]:
            no_pose += 1
            skipped.append(Skipped(source, f"no pose: {lookup.reasons[n]}"))
            continue
        d = int(pair[n])
        records.append(
            BagFrameRecord(
                index=int(i),
                timestamp=stamp / 1e9,
                color=root,
                depth=root,
                pose=np.ascontiguousarray(lookup.matrices[n]),
                color_key=color_stream.keys[int(i)],
                depth_key=depth_stream.keys[d],
                color_from_depth=None if color_from_depth is None else color_from_depth[d],
            )
        )
    if not records:
        raise DatasetError(
            f"{bag}: no usable frame among {len(order)} {color_topic} images ({no_depth} without depth within"
            f" {options['sync_tolerance']} s, {no_pose} without a pose); first reason: "
            f"{skipped[0].reason if skipped else 'none'}"
        )
    summary = (
        f"{bag}: {len(records)} frames from {color_topic} + {depth_topic}, poses in {world!r}; skipped {len(skipped)}"
        f" of {len(order)} color images ({no_pose} without a pose inside the TF buffer's range, {no_depth} without"
        f" depth within {options['sync_tolerance'] * 1e3:g} ms)"
    )
    (_LOG.warning if skipped else _LOG.info)("%s", summary)
    notes.insert(0, summary)
    camera = _Camera(
        color_type, depth_type, color_model, color_coeffs, depth_model, depth_coeffs, options["depth_unit"]
    )
    connection_ids = [c.id for t in (color_topic, depth_topic) for c in infos[t].connections]
    used = {"color": color_topic, "depth": depth_topic, "camera_info": color_info or "", "poses": pose_source}
    if depth_model is not None:
        used["depth_camera_info"] = depth_info or ""
    return RosbagDataset(
        root,
        color_model.intrinsics,
        records,
        camera,
        connection_ids,
        skipped=skipped,
        notes=notes,
        topics=used,
        lookahead=options["lookahead"],
    )


def _info_changed(a: Any, b: Any) -> bool:
    ka = np.asarray(getattr(a, "k", getattr(a, "K", [])), np.float64)
    kb = np.asarray(getattr(b, "k", getattr(b, "K", [])), np.float64)
    return ka.shape != kb.shape or not np.allclose(ka, kb) or (a.width, a.height) != (b.width, b.height)


def _color_model(
    bag: str,
    topics: BagTopics,
    color_topic: str,
    color_info: str | None,
    infos_read: dict[str, Any],
    intrinsics: Intrinsics | None,
    stream: _Stream,
) -> CameraModel:
    """The color camera: its CameraInfo, or the ``intrinsics`` option."""
    if intrinsics is not None:
        if not isinstance(intrinsics, Intrinsics):
            raise TypeError(f"intrinsics: expected an Intrinsics, got {type(intrinsics).__name__}")
        return CameraModel(intrinsics, "", (), stream.frame_id)
    if color_info is None or color_info not in infos_read:
        problem = f"no sensor_msgs/CameraInfo for {color_topic}" + (
            f" ({color_info} has no messages)" if color_info else ""
        )
        raise DatasetError(f"{bag}: {problem}; {topics.listing()}; pass --camera-info-topic (or intrinsics=)")
    return camera_model(infos_read[color_info], f"{bag}: {color_info}")


def _poses(
    bag: str,
    topics: BagTopics,
    tf: TransformBuffer,
    pose_samples: dict[str, list[tuple[int, str, str, np.ndarray, np.ndarray]]],
    options: dict[str, Any],
    camera_frame: str,
    stamps: np.ndarray,
) -> tuple[str, Any, str]:
    """``(world frame, lookup of T_world_camera at the stamps, a description of the pose source)``."""
    given_topic, world = options["pose_topic"], options["world_frame"]
    world = clean_frame(world) if world else None
    if given_topic is None:
        camera_known = bool(camera_frame) and tf.knows(camera_frame)
        moving = camera_known and any(not e.static for e in tf.path_to_root(camera_frame))
        if camera_known and world is not None and tf.chain(world, camera_frame) is not None:
            lookup = tf.lookup(world, camera_frame, stamps, options["max_pose_gap"])
            return world, lookup, _tf_source(lookup, world, camera_frame)
        if moving and world is None:
            root = tf.root_of(camera_frame)
            lookup = tf.lookup(root, camera_frame, stamps, options["max_pose_gap"])
            return root, lookup, _tf_source(lookup, root, camera_frame)
        if len(topics.poses) == 1:
            given_topic = next(iter(topics.poses))
        elif len(topics.poses) > 1:
            raise DatasetError(
                f"{bag}: the TF does not move the camera frame {camera_frame!r} and there are several pose topics;"
                f" {topics.listing()}; choose with --pose-topic (or --world-frame / --camera-frame)"
            )
        elif camera_known:
            root = world or tf.root_of(camera_frame)
            if tf.chain(root, camera_frame) is None:
                raise DatasetError(f"{bag}: --world-frame {root!r} is not linked to the camera frame by the TF")
            lookup = tf.lookup(root, camera_frame, stamps, options["max_pose_gap"])
            return root, lookup, _tf_source(lookup, root, camera_frame) + " (static: the camera does not move)"
        else:
            frames = ", ".join(tf.frames()) or "none"
            raise DatasetError(
                f"{bag}: no poses for the camera frame {camera_frame!r}: it is not in the TF (frames: {frames})"
                f" and there is no pose topic; {topics.listing()}; choose with --camera-frame, --pose-topic or"
                " --world-frame"
            )
    samples = pose_samples[given_topic]
    if not samples:
        raise DatasetError(f"{bag}: pose topic {given_topic} has no messages")
    parent = samples[0][1] or f"{given_topic} frame"
    child = samples[0][2] or clean_frame(options["pose_frame"] or "") or camera_frame
    edge = make_edge(parent, child, [(s, t, q) for s, _, _, t, q in samples], False, given_topic)
    buffer = _with_edge(tf, edge)
    if child != camera_frame and buffer.chain(child, camera_frame) is None:
        raise DatasetError(
            f"{bag}: {given_topic} gives poses of {child!r} but the TF links it to no camera frame {camera_frame!r}"
            f" (TF frames: {', '.join(tf.frames()) or 'none'}); pass --camera-frame {child} if these are the"
            " camera's own poses"
        )
    root = world or buffer.root_of(camera_frame)
    if buffer.chain(root, camera_frame) is None:
        raise DatasetError(f"{bag}: --world-frame {root!r} is not linked to {given_topic}'s frame {parent!r}")
    lookup = buffer.lookup(root, camera_frame, stamps, options["max_pose_gap"])
    via = f" and the TF from {child} to {camera_frame}" if child != camera_frame else ""
    return root, lookup, f"{given_topic} ({parent} -> {child}){via}, in {root}"


def _with_edge(tf: TransformBuffer, edge: Edge) -> TransformBuffer:
    buffer = TransformBuffer()
    buffer._edges = dict(tf.edges)  # noqa: SLF001 - a copy of the tree with one edge replaced
    buffer.notes = tf.notes
    buffer.replace_child(edge.child, edge)
    return buffer


def _tf_source(lookup: Any, world: str, camera: str) -> str:
    """E.g. ``TF map -> base_link (/tf, 8 samples, ...) -> camera_link (/tf_static, static) -> ...``."""
    edges = [e.describe().split(" -> ", 1)[1] for e in reversed(lookup.chain)]
    return f"TF {world} -> {' -> '.join(edges)}" if edges else f"TF: {camera} is {world}"


def _depth_geometry(
    bag: str,
    tf: TransformBuffer,
    color: CameraModel,
    camera_frame: str,
    depth: tuple[str, str | None, tuple[int, int]],
    infos_read: dict[str, Any],
    stream: _Stream,
    depth_stamps: np.ndarray,
    pair: np.ndarray,
) -> tuple[CameraModel | None, tuple[float, ...] | None, np.ndarray | None]:
    """``(depth camera, its distortion, T_color_depth per depth message)``, or Nones when depth is registered.

    Depth is registered to color when it is in the color camera's frame (or names none), has the color image's size
    and, where it has a CameraInfo, the same intrinsics and distortion.
    """
    depth_topic, depth_info, size = depth
    depth_frame = stream.frame_id
    model = camera_model(infos_read[depth_info], f"{bag}: {depth_info}") if depth_info in infos_read else None
    same_frame = not depth_frame or depth_frame in (camera_frame, color.frame_id)
    k = color.intrinsics
    same_camera = size == (k.width, k.height) and (
        model is None or (model.intrinsics == k and model.coefficients == color.coefficients)
    )
    if same_frame and same_camera:
        return None, None, None
    if model is None:
        raise DatasetError(
            f"{bag}: {depth_topic} (frame {depth_frame!r}, {size[0]}x{size[1]}) is not registered to the color camera"
            f" ({camera_frame!r}, {k.width}x{k.height}) and has no CameraInfo of its own; pass"
            " --depth-camera-info-topic"
        )
    kd = model.intrinsics
    if size != (kd.width, kd.height):
        raise DatasetError(
            f"{bag}: {depth_topic} images are {size[0]}x{size[1]} but {depth_info} describes {kd.width}x{kd.height}"
        )
    coeffs = check_distortion(model.distortion_model, model.coefficients, f"{bag}: {depth_info}")
    if same_frame:
        return model, coeffs, np.broadcast_to(np.eye(4), (depth_stamps.size, 4, 4))
    if not tf.knows(depth_frame) or not tf.knows(camera_frame) or tf.chain(camera_frame, depth_frame) is None:
        raise DatasetError(
            f"{bag}: {depth_topic} (frame {depth_frame!r}) is not registered to the color camera ({camera_frame!r})"
            f" and the TF has no transform between the two (TF frames: {', '.join(tf.frames()) or 'none'})"
        )
    needed = np.unique(pair[pair >= 0])
    matrices = np.broadcast_to(np.eye(4), (depth_stamps.size, 4, 4)).copy()
    lookup = tf.lookup(camera_frame, depth_frame, depth_stamps[needed])
    if not lookup.valid.all():
        bad = int(np.flatnonzero(~lookup.valid)[0])
        raise DatasetError(f"{bag}: no depth-to-color transform for {depth_topic}: {lookup.reasons[bad]}")
    matrices[needed] = lookup.matrices
    return model, coeffs, matrices


__all__ = ["FORMAT", "BagFrameRecord", "MessageKey", "RosbagDataset", "is_rosbag", "read_rosbag"]
