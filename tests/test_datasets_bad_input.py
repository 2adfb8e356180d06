"""Dataset readers refuse what they cannot map honestly: 8-bit depth, non-finite poses (except ScanNet's marker).

Rule (:mod:`o2vmap.datasets.poses`): a pose with NaN or inf is refused with the file and line, in every format,
except ScanNet's documented lost-tracking marker (a pose file of all ``-inf``), which is skipped, recorded and
counted in a logged warning; the kept frames keep their source numbers.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from o2vmap.datasets import DatasetError, load
from o2vmap.datasets.images import read_depth
from test_datasets_readers import H, W, _pose_text, _replica, _scannet, _sevenscenes, _tum


def test_8_bit_depth_is_refused_naming_the_file(tmp_path: Path) -> None:
    png = tmp_path / "d.png"
    cv2.imwrite(str(png), np.full((H, W), 100, np.uint8))
    with pytest.raises(DatasetError, match=r"d\.png: expected a 16-bit depth image, got an 8-bit one"):
        read_depth(png, 1000.0)
    cv2.imwrite(str(png), np.full((H, W, 3), 100, np.uint16))
    with pytest.raises(DatasetError, match=r"d\.png: expected a single-channel 16-bit depth image"):
        read_depth(png, 1000.0)
    cv2.imwrite(str(png), np.full((H, W), 1000, np.uint16))
    np.testing.assert_allclose(read_depth(png, 1000.0), 1.0)


def test_8_bit_depth_in_a_dataset_fails_when_the_frame_is_read(tmp_path: Path) -> None:
    root = _replica(tmp_path / "r")
    cv2.imwrite(str(root / "results" / "depth000001.png"), np.full((H, W), 50, np.uint8))
    ds = load(root)
    ds[0]
    with pytest.raises(DatasetError, match=r"depth000001\.png: expected a 16-bit depth image"):
        ds[1]


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_replica_non_finite_pose_line_is_refused(tmp_path: Path, bad: str) -> None:
    root = _replica(tmp_path / "r")
    lines = (root / "traj.txt").read_text().splitlines()
    lines[1] = " ".join([bad] + lines[1].split()[1:])
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"traj\.txt:2: invalid camera-to-world pose: non-finite"):
        load(root)
    with pytest.raises(DatasetError, match=r"traj\.txt:2: .*non-finite"):
        load(root, invalid_poses="skip")  # skipping non-rigid poses does not skip non-finite ones


def test_tum_non_finite_or_zero_quaternion_is_refused(tmp_path: Path) -> None:
    root = _tum(tmp_path / "seq")
    text = (root / "groundtruth.txt").read_text().splitlines()
    fields = text[2].split()
    text[2] = " ".join(fields[:4] + ["0", "0", "0", "0"])  # zero quaternion: no rotation at all
    (root / "groundtruth.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(DatasetError, match=r"groundtruth\.txt:3: invalid camera-to-world pose: non-finite"):
        load(root)
    text[2] = " ".join(fields[:1] + ["nan"] + fields[2:])
    (root / "groundtruth.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(DatasetError, match=r"groundtruth\.txt:3: .*non-finite"):
        load(root)


def test_scannet_lost_tracking_marker_is_skipped_counted_and_not_renumbered(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = _scannet(tmp_path / "scene0000_00")  # pose/1.txt holds the marker (all -inf)
    with caplog.at_level(logging.WARNING, logger="o2vmap.datasets.poses"):
        ds = load(root)
    assert list(ds.indices) == [0, 2, 3]  # source numbers are kept
    assert ds[1].index == 2
    assert len(ds.skipped) == 1 and "lost-tracking marker" in ds.skipped[0].reason
    assert any(
        "skipped 1 frame(s)" in r.getMessage() and "lost-tracking marker" in r.getMessage() for r in caplog.records
    )


def test_scannet_other_non_finite_pose_is_refused(tmp_path: Path) -> None:
    root = _scannet(tmp_path / "scene0000_00")
    m = np.eye(4)
    m[0, 3] = np.nan
    (root / "pose" / "2.txt").write_text(_pose_text(m))
    with pytest.raises(
        DatasetError, match=r"pose/2\.txt: invalid camera-to-world pose: non-finite .*only a matrix of -inf"
    ):
        load(root)


def test_sevenscenes_partial_inf_is_refused(tmp_path: Path) -> None:
    root = _sevenscenes(tmp_path / "k")
    m = np.eye(4)
    m[2, 2] = np.inf
    (root / "frame-000002.pose.txt").write_text(_pose_text(m))
    with pytest.raises(DatasetError, match=r"frame-000002\.pose\.txt: invalid camera-to-world pose: non-finite"):
        load(root)
