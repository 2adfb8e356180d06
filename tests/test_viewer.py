"""``o2vmap view`` on the tiny sim run: the scene arrays, the viser viewer in-process, and the page in headless Chromium.

The browser test starts ``o2vmap view RUN --port 0`` as a process, opens the page in Debian's Chromium (driven over
the DevTools protocol, WebGL on SwiftShader), types a query into the GUI's text box and reads the reported top
instance from the page's text: it must be the instance whose centroid is nearest the queried object's true position
(the center of its ground-truth box). A screenshot is saved under ``$O2V_TEST_ARTIFACTS`` (default: the test's tmp
folder) and its path printed. With ``O2V_REQUIRE_BROWSER=1`` (set by ``.ci/run``) a missing Chromium fails the test
instead of skipping it, so CI cannot pass without running it.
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
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")
pytest.importorskip("viser", reason="the viewer needs viser (pip install 'o2vmap[viewer]')")

import o2vmap  # noqa: E402
from agent_run import FRAMES, build_run  # noqa: E402
from cdp_browser import HeadlessChromium, find_chromium  # noqa: E402
from o2vmap.io.run_access import load_run_for_queries  # noqa: E402
from test_cli_run import _objects, _visible_class  # noqa: E402

REQUIRE_BROWSER = "O2V_REQUIRE_BROWSER"
"""Environment variable: when "1", a missing Chromium fails the browser test (CI sets it) instead of skipping it."""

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
    return build_run(tmp_path_factory)[0]  # the run shared with the agent tests: mapped once per session


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_run(tmp_path_factory)[1]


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
    from o2vmap.viz.scene_data import build_scene_data, hits_markdown, relevance_at, relevance_colors
    from o2vmap.viz.viewer import MapViewer

    mapper, info = load_run_for_queries(run_dir)
    scene_data = build_scene_data(mapper, info, with_mesh=False)
    viewer = MapViewer(mapper, scene_data, port=0, top_k=2)
    try:
        assert re.fullmatch(r"http://127\.0\.0\.1:[1-9]\d*", viewer.url)  # a real port, not 0
        name = _visible_class(scene)
        view = viewer.show_query(name)
        expected = _expected_top(scene, run_dir, name)
        assert view.top.id == expected and len(view.hits) == 2
        assert f"Top instance: **{expected}**" in viewer.results.content
        # the points shown are colored by the query's own relevance (recomputed here from the mapper) ...
        leaf_ids, rel, _ = mapper.voxel_relevance(name)
        shown = np.asarray(viewer._points.colors)
        assert np.array_equal(shown, relevance_colors(relevance_at(leaf_ids, rel, scene_data.leaf_ids)))
        # ... so the top instance's box is redder than the rest of the map (JET: red = relevant)
        lo, hi = np.asarray(view.top.extent_min), np.asarray(view.top.extent_max)
        inside = np.all((scene_data.points >= lo) & (scene_data.points <= hi), axis=1)
        redness = shown[:, 0].astype(float) - shown[:, 2]
        assert inside.any() and redness[inside].mean() > redness[~inside].mean() + 50
        viewer.clear_query()
        assert viewer.results.content == hits_markdown(None) and viewer.view is None
        assert np.array_equal(np.asarray(viewer._points.colors), scene_data.colors)  # the field's colors again
    finally:
        viewer.stop()


def test_a_viewer_started_without_the_field_adds_its_colors_and_mesh(run_dir: Path, scene: Path) -> None:
    from o2vmap.viz.scene_data import build_scene_data, height_colors
    from o2vmap.viz.viewer import MapViewer

    mapper, info = load_run_for_queries(run_dir)
    scene_data = build_scene_data(mapper, info, with_field=False)
    assert not mapper.field_loaded  # serving needs no field
    assert scene_data.color_source == "height" and scene_data.mesh_vertices is None
    assert np.array_equal(scene_data.colors, height_colors(scene_data.points, scene_data.up))
    viewer = MapViewer(mapper, scene_data, port=0, top_k=2)
    try:
        name = _visible_class(scene)
        before = viewer.show_query(name)
        colors = mapper.field_colors(scene_data.points)
        assert viewer.add_field(colors, with_mesh=True)
        assert scene_data.color_source == "field" and np.array_equal(scene_data.colors, colors)
        assert scene_data.mesh_vertices is not None and viewer._mesh is not None and not viewer._show_mesh.disabled
        assert viewer.view is not None and viewer.view.top.id == before.top.id  # the query is shown on the mesh too
        assert viewer.view.mesh_colors is not None and len(viewer.view.mesh_colors) == len(scene_data.mesh_vertices)
        viewer.clear_query()
        assert np.array_equal(np.asarray(viewer._points.colors), colors)  # the field's colors, not gray any more
        assert "field colors" in viewer._summary.content
    finally:
        viewer.stop()


class _CountingMapper:
    """Forwards to a mapper and counts the queries (the viewer's text box should not query on every keystroke)."""

    def __init__(self, mapper: Any) -> None:
        self._mapper = mapper
        self.texts: list[str] = []

    def query(self, text: str, top_k: int = 5) -> Any:
        self.texts.append(text)
        return self._mapper.query(text, top_k=top_k)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._mapper, name)


def test_typing_queries_once_after_the_last_keystroke(run_dir: Path, scene: Path) -> None:
    from o2vmap.viz.scene_data import build_scene_data
    from o2vmap.viz.viewer import MapViewer

    mapper, info = load_run_for_queries(run_dir)
    counting = _CountingMapper(mapper)
    viewer = MapViewer(counting, build_scene_data(mapper, info), port=0, query_delay=0.3)
    try:
        name = _visible_class(scene)
        meshes: list[Any] = []
        original = viewer._add_mesh
        viewer._add_mesh = lambda colors: meshes.append(colors) or original(colors)  # type: ignore[method-assign]
        for end in range(1, len(name) + 1):  # keystrokes, 20 ms apart
            viewer.query_box.value = name[:end]
            time.sleep(0.02)
        deadline = time.monotonic() + 30
        while viewer.view is None and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)  # nothing else is still on its way
        assert counting.texts == [name] and viewer.view is not None and viewer.view.text == name
        assert len(meshes) == 1  # the mesh was re-sent once, for the one query
        # the mesh hidden: a query recolors it only when it is shown again
        with viewer._lock:  # what the "Mesh" checkbox does
            viewer._set_mesh_visible_locked(False)
        viewer.show_query("table")
        assert len(meshes) == 1
        with viewer._lock:
            viewer._set_mesh_visible_locked(True)
        assert len(meshes) == 2 and viewer._mesh.visible
    finally:
        viewer.stop()


def test_a_viewer_that_fails_to_build_stops_its_server(run_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import viser

    from o2vmap.viz.scene_data import build_scene_data
    from o2vmap.viz.viewer import MapViewer

    mapper, info = load_run_for_queries(run_dir)
    stopped: list[bool] = []
    original_stop = viser.ViserServer.stop
    monkeypatch.setattr(viser.ViserServer, "stop", lambda self: stopped.append(True) or original_stop(self))

    def broken(self: Any, title: str) -> None:
        raise RuntimeError("GUI failed")

    monkeypatch.setattr(MapViewer, "_add_gui", broken)
    with pytest.raises(RuntimeError, match="GUI failed"):
        MapViewer(mapper, build_scene_data(mapper, info, with_mesh=False), port=0)
    assert stopped == [True]


def _alive(pid: int) -> bool:
    """True while process ``pid`` runs (a zombie waiting to be reaped counts as ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def test_a_failed_browser_start_leaves_nothing_behind(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = tmp_path / "fake-chromium"  # starts a child, never opens DevTools
    pids = tmp_path / "pids"
    fake.write_text(f'#!/bin/sh\nsleep 300 &\necho $$ $! > "{pids}"\nwait\n')
    fake.chmod(0o755)
    browser = HeadlessChromium(str(fake), "about:blank", timeout=1.0)
    profile = Path(browser._profile)
    with pytest.raises(TimeoutError, match="DevTools"):
        with browser:
            pass
    started = [int(p) for p in pids.read_text().split()]
    assert len(started) == 2  # the browser and its child
    deadline = time.monotonic() + 5.0  # killed at once; an orphaned child is reaped by init soon after
    while any(_alive(pid) for pid in started) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(pid) for pid in started)
    assert not profile.exists()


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


def _chromium_or_skip() -> str:
    """The Chromium binary; else skip the test, or fail it when ``O2V_REQUIRE_BROWSER=1``."""
    chromium = find_chromium()
    if chromium is None:
        why = "no Chromium found (bash scripts/install_browser.sh installs Debian's; or set O2V_CHROMIUM)"
        if os.environ.get(REQUIRE_BROWSER) == "1":
            pytest.fail(f"{why}; {REQUIRE_BROWSER}=1 requires the browser test to run")
        pytest.skip(why)
    return chromium


def test_a_missing_browser_fails_when_required(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("O2V_CHROMIUM", str(tmp_path / "no-such-chromium"))
    monkeypatch.delenv(REQUIRE_BROWSER, raising=False)
    with pytest.raises(pytest.skip.Exception):
        _chromium_or_skip()
    monkeypatch.setenv(REQUIRE_BROWSER, "1")
    with pytest.raises(pytest.fail.Exception, match=f"{REQUIRE_BROWSER}=1"):
        _chromium_or_skip()


def test_browser_query_reports_the_object(run_dir: Path, scene: Path, tmp_path: Path) -> None:
    chromium = _chromium_or_skip()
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
