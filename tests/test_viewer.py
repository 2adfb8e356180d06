"""``o2vmap view`` on the tiny sim run: the scene arrays, the viser viewer in-process, and the page in headless Chromium.

The browser test starts ``o2vmap view RUN --port 0`` as a process, opens the page in Debian's Chromium (driven over
the DevTools protocol, WebGL on SwiftShader), types a query into the GUI's text box and reads the reported top
instance from the page's text: it must be the instance whose centroid is nearest the queried object's true position
(the center of its ground-truth box). A screenshot is saved under ``$O2V_TEST_ARTIFACTS`` (default: the test's tmp
folder) and its path printed.
"""

from __future__ import annotations

import json
import os
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")
pytest.importorskip("viser", reason="the viewer needs viser (pip install 'o2vmap[viewer]')")

import o2vmap  # noqa: E402
from cdp_browser import HeadlessChromium, find_chromium  # noqa: E402
from o2vmap import cli  # noqa: E402
from o2vmap.commands.common import load_run_for_queries  # noqa: E402
from test_cli_run import FRAMES, HEIGHT, WIDTH, _map_args, _objects, _visible_class  # noqa: E402

FOCUS_QUERY_BOX = """(() => {
  const label = [...document.querySelectorAll('label')].find((e) => e.textContent.trim() === 'Query');
  let node = label;
  while (node && !node.querySelector('input')) node = node.parentElement;
  const input = node && node.querySelector('input');
  if (!input) return false;
  input.focus();
  return document.activeElement === input;
})()"""
"""Focus the text input labelled "Query" (viser's labels are not tied to their inputs); true once focused."""


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from o2vmap.datasets.sim import make_scene

    return make_scene(tmp_path_factory.mktemp("scene") / "tabletop", "tabletop", FRAMES, 0, WIDTH, HEIGHT)


@pytest.fixture(scope="module")
def run_dir(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "full"
    assert cli.main(_map_args(scene, out)) == 0
    return out


def _expected_top(scene: Path, run_dir: Path, name: str) -> int:
    """Id of the instance whose centroid is nearest the true center of an object of class ``name``."""
    truth = np.array(
        [(np.array(o["aabb_min"]) + o["aabb_max"]) / 2 for o in _objects(scene).values() if o["class"] == name]
    )
    instances = json.loads((run_dir / "instances.json").read_text())
    ids = np.array([i["id"] for i in instances])
    centroids = np.array([i["centroid"] for i in instances])
    distance = np.linalg.norm(centroids[:, None, :] - truth[None, :, :], axis=2).min(axis=1)
    return int(ids[np.argmin(distance)])


def _artifacts(tmp_path: Path) -> Path:
    root = Path(os.environ.get("O2V_TEST_ARTIFACTS", str(tmp_path)))
    root.mkdir(parents=True, exist_ok=True)
    return root


def test_scene_data_and_query_view(run_dir: Path, scene: Path) -> None:
    from o2vmap.viz.scene_data import build_scene_data, query_view

    mapper, info = load_run_for_queries(run_dir)
    data = build_scene_data(mapper, info)
    leaves = info.manifest["summary"]["leaves"]
    assert data.points.shape == (leaves, 3) and data.colors.shape == (leaves, 3) and data.color_source == "field"
    assert data.colors.std() > 0  # the field's colors, not one flat color
    assert data.instance_ids.size == info.manifest["summary"]["instances"] == data.box_edges.shape[0] // 12
    assert data.poses.shape == (FRAMES, 4, 4) and data.up.tolist() == [0, 0, 1]  # the sim is z-up
    assert data.mesh_vertices is not None and data.mesh_leaves.shape == (data.mesh_vertices.shape[0],)
    name = _visible_class(scene)
    view = query_view(mapper, data, name, top_k=3)
    assert 1 <= len(view.hits) <= 3 and view.top.id == _expected_top(scene, run_dir, name)
    inside = np.all((data.points >= view.top.extent_min) & (data.points <= view.top.extent_max), axis=1)
    assert inside.any() and view.relevance[inside].mean() > view.relevance[~inside].mean()
    assert view.point_colors.shape == data.colors.shape and view.mesh_colors.shape == data.mesh_colors.shape
    with pytest.raises(ValueError, match="text"):
        query_view(mapper, data, "  ")


def test_viewer_in_process(run_dir: Path, scene: Path) -> None:
    from o2vmap.viz.scene_data import build_scene_data, hits_markdown
    from o2vmap.viz.viewer import MapViewer

    mapper, info = load_run_for_queries(run_dir)
    viewer = MapViewer(mapper, build_scene_data(mapper, info, with_mesh=False), port=0, top_k=2)
    try:
        assert re.fullmatch(r"http://127\.0\.0\.1:\d+", viewer.url)
        name = _visible_class(scene)
        view = viewer.show_query(name)
        expected = _expected_top(scene, run_dir, name)
        assert view.top.id == expected and len(view.hits) == 2
        assert f"Top instance: **{expected}**" in viewer.results.content
        assert np.array_equal(viewer._points.colors, view.point_colors)
        viewer.clear_query()
        assert viewer.results.content == hits_markdown(None) and viewer.view is None
    finally:
        viewer.stop()


class _ViewerProcess:
    """``o2vmap view RUN --port 0`` in a child process; :attr:`url` once it serves."""

    def __init__(self, run_dir: Path) -> None:
        env = dict(os.environ, OMP_NUM_THREADS="1")
        package_root = str(Path(o2vmap.__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join([package_root, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        args = [sys.executable, "-m", "o2vmap.cli", "view", str(run_dir), "--port", "0", "--host", "127.0.0.1"]
        self.process = subprocess.Popen(
            args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, bufsize=1
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.put(line)

    def wait_url(self, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.process.poll() is not None:
                    break
                continue
            self.output.append(line)
            match = re.search(r"o2vmap view: serving .* at (http://\S+)", line)
            if match:
                return match.group(1)
        raise AssertionError(f"o2vmap view did not start (exit {self.process.poll()}):\n{''.join(self.output)}")

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def test_browser_query_reports_the_object(run_dir: Path, scene: Path, tmp_path: Path) -> None:
    chromium = find_chromium()
    if chromium is None:
        pytest.skip("no Chromium found (bash scripts/install_browser.sh installs Debian's; or set O2V_CHROMIUM)")
    name = _visible_class(scene)
    expected = _expected_top(scene, run_dir, name)
    start = time.monotonic()
    phases: dict[str, float] = {}
    server = _ViewerProcess(run_dir)
    try:
        url = server.wait_url(timeout=60)
        phases["viewer started"] = time.monotonic() - start
        with HeadlessChromium(chromium, url) as page:
            page.wait_for(FOCUS_QUERY_BOX, timeout=30, what="the Query text box")
            phases["page loaded"] = time.monotonic() - start
            page.type_text(name)
            pattern = re.compile(rf"Query\s+{re.escape(name)}\s+Top instance: (\d+) \(score ([\d.]+)\)")
            deadline = time.monotonic() + 20
            while (match := pattern.search(page.text())) is None and time.monotonic() < deadline:
                time.sleep(0.1)
            assert match is not None, f"the page never reported a top instance:\n{page.text()}"
            phases["answered"] = time.monotonic() - start
            page.evaluate("document.querySelectorAll('.mantine-Notification-closeButton').forEach((b) => b.click())")
            page.evaluate("document.activeElement.blur()")  # no blinking caret: consecutive captures can agree
            shot = page.screenshot(_artifacts(tmp_path) / "viewer_query.png")
            phases["screenshot"] = time.monotonic() - start
            print(f"viewer screenshot: {shot}")
            print("browser test phases (s since start): " + ", ".join(f"{k} {v:.1f}" for k, v in phases.items()))
        assert int(match.group(1)) == expected, (match.group(0), expected)
        image = cv2.imread(str(shot))
        assert image is not None and image.shape[:2] == (640, 1024)
        assert len(np.unique(image.reshape(-1, 3), axis=0)) > 50  # a rendered scene, not a blank page
    finally:
        server.stop()
