"""Image I/O for the readers and the writer (cv2), and the color/depth size policy."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from o2vmap.datasets.errors import DatasetError

SizeMismatch = Literal["reject", "resize_depth", "resize_color"]
"""What to do when color and depth differ in size: raise, resize depth to the color size (nearest
neighbour, so no depth is invented between surfaces), or resize color to the depth size (area
interpolation)."""

SIZE_MISMATCH_CHOICES: tuple[str, ...] = ("reject", "resize_depth", "resize_color")


def read_color(path: Path) -> np.ndarray:
    """Read an 8-bit color image (.png or .jpg) as RGB.

    Args:
        path: Image file; grayscale is expanded to 3 channels, alpha dropped, 16-bit scaled down to 8 bits.

    Returns:
        uint8 (H, W, 3) RGB.
    """
    image = _imread(path, cv2.IMREAD_UNCHANGED)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise DatasetError(f"{path}: expected an 8-bit color image, got {image.dtype}")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    elif image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    else:
        raise DatasetError(f"{path}: unsupported channel count {image.shape[2]}")
    return np.ascontiguousarray(image)


def read_depth(path: Path, scale: float, invalid: Iterable[int] = ()) -> np.ndarray:
    """Read a 16-bit depth image as float32 meters (an 8-bit image is refused).

    Args:
        path: 16-bit single-channel PNG.
        scale: Stored units per meter (meters = value / scale), e.g. 1000 for millimetres.
        invalid: Stored values that mean "no measurement" besides 0 (e.g. 65535 in 7-Scenes); they become 0.

    Returns:
        float32 (H, W) meters, 0 = no measurement.

    Raises:
        DatasetError: Not a single-channel 16-bit image (names the file).
    """
    raw = _imread(path, cv2.IMREAD_UNCHANGED)
    if raw.dtype == np.uint8:
        raise DatasetError(
            f"{path}: expected a 16-bit depth image, got an 8-bit one (256 levels cannot hold depth: it is likely "
            "a color or visualisation image, or was converted by a tool that drops bits)"
        )
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise DatasetError(f"{path}: expected a single-channel 16-bit depth image, got {raw.dtype} {raw.shape}")
    depth = raw.astype(np.float32) / np.float32(scale)
    bad = np.isin(raw, np.asarray(list(invalid), dtype=raw.dtype)) if invalid else None
    if bad is not None:
        depth[bad] = 0.0
    return depth


def read_instances(path: Path) -> np.ndarray:
    """Read a 16-bit instance-id image (0 = none) as int32 (H, W)."""
    raw = _imread(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.uint8):
        raise DatasetError(f"{path}: expected a single-channel 16-bit instance image, got {raw.dtype} {raw.shape}")
    return raw.astype(np.int32)


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image file (decodes it; used once per dataset)."""
    image = _imread(path, cv2.IMREAD_UNCHANGED)
    return int(image.shape[1]), int(image.shape[0])


def match_sizes(rgb: np.ndarray, depth: np.ndarray, mode: SizeMismatch, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Bring color and depth to one size according to ``mode``.

    Args:
        rgb: uint8 (H, W, 3).
        depth: float32 (h, w).
        mode: See :data:`SizeMismatch`.
        where: Names the frame's files in the error.

    Returns:
        ``(rgb, depth)`` of equal height and width.

    Raises:
        DatasetError: Sizes differ and ``mode`` is ``"reject"``.
    """
    if rgb.shape[:2] == depth.shape:
        return rgb, depth
    if mode == "resize_depth":
        depth = cv2.resize(depth, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST)
    elif mode == "resize_color":
        rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
    else:
        raise DatasetError(
            f"{where}: color is {rgb.shape[1]}x{rgb.shape[0]} but depth is {depth.shape[1]}x{depth.shape[0]};"
            " pass size_mismatch='resize_depth' (nearest) or 'resize_color' to resize"
        )
    return rgb, depth


def write_png(path: Path, image: np.ndarray) -> None:
    """Write a PNG (uint8 RGB (H, W, 3) or uint16 (H, W)), raising with the path on failure."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    if not cv2.imwrite(str(path), data):
        raise OSError(f"cannot write image {path}")


def _imread(path: Path, flags: int) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    image = cv2.imread(str(path), flags)
    if image is None:
        raise DatasetError(f"{path}: cannot decode image (corrupt or unsupported format)")
    return image
