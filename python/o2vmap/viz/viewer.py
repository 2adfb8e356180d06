"""The viser web viewer of a run: map points and mesh, instance boxes, camera trajectory, and a text query box.

Typing a query recolors the points (and mesh) by relevance, lists the best instances (id, score, centroid) in a
markdown panel and highlights the top instance's box. The query runs :data:`QUERY_DELAY_S` after the last keystroke
(not on every one), and the mesh, whose vertex colors can only be changed by sending it again, is re-sent only while
it is shown. The arrays come from :mod:`o2vmap.viz.scene_data`; this module only wires them to viser (the only module
that imports it).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np

from o2vmap.viz.scene_data import QueryView, SceneData, box_edges, hits_markdown, query_view

_BOX_COLOR = (150, 150, 150)
_TOP_COLOR = (255, 40, 200)
_CAMERA_COLOR = (40, 90, 220)
QUERY_DELAY_S = 0.3
"""Seconds after the last keystroke in the query box before the query runs."""


class MapViewer:
    """A viser server showing one run; queries typed in its GUI are answered with the run's mapper.

    Example:
        >>> mapper, info = load_run_for_queries(run_dir)  # doctest: +SKIP
        >>> viewer = MapViewer(mapper, build_scene_data(mapper, info), port=0)  # doctest: +SKIP
        >>> print(viewer.url)  # doctest: +SKIP
        >>> viewer.show_query("teddy bear").top.id  # doctest: +SKIP
    """

    def __init__(
        self,
        mapper: Any,
        scene: SceneData,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        top_k: int = 5,
        max_cameras: int = 24,
        title: str = "o2vmap",
        query_delay: float = QUERY_DELAY_S,
    ) -> None:
        """Start the server and add the scene and the GUI.

        Args:
            mapper: The run's :class:`o2vmap.mapper.Mapper` (answers the queries).
            scene: The arrays to draw (:func:`o2vmap.viz.scene_data.build_scene_data` of ``mapper``).
            host: Address to listen on.
            port: Port to listen on (0: any free port; a busy one is replaced by the next free one).
            top_k: Instances listed per query.
            max_cameras: At most this many camera frustums along the trajectory (evenly spaced).
            title: First line of the GUI panel.
            query_delay: Seconds after the last keystroke before a typed query runs (0: at once).

        Raises:
            ValueError: ``top_k`` < 1, ``max_cameras`` < 0 or ``query_delay`` < 0 (the message names it).
        """
        import viser

        if top_k < 1:
            raise ValueError(f"top_k: expected >= 1, got {top_k}")
        if max_cameras < 0:
            raise ValueError(f"max_cameras: expected >= 0, got {max_cameras}")
        if not query_delay >= 0:
            raise ValueError(f"query_delay: expected >= 0 seconds, got {query_delay}")
        self.mapper = mapper
        self.scene = scene
        self.top_k = int(top_k)
        self.query_delay = float(query_delay)
        self.view: QueryView | None = None
        self._lock = threading.Lock()  # the shown query, the point colors and the mesh handle
        self._shown: str = ""
        self._timer: threading.Timer | None = None
        self._timer_lock = threading.Lock()
        self._mesh_colors: np.ndarray | None = scene.mesh_colors  # what the mesh should show
        self._mesh_stale = False  # the mesh was hidden when its colors changed: re-send it when shown
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        try:
            self.server.scene.set_up_direction(tuple(float(x) for x in scene.up))
            self._add_scene(int(max_cameras))
            self._add_gui(title)
        except BaseException:
            self.server.stop()  # a half-built viewer must not keep serving
            raise

    @property
    def url(self) -> str:
        """The viewer's address (``http://host:port``)."""
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    # ------------------------------------------------------------------ scene

    def _add_scene(self, max_cameras: int) -> None:
        s, scene = self.server.scene, self.scene
        self._points = s.add_point_cloud(
            "/map/points",
            scene.points,
            scene.colors,
            point_size=0.6 * scene.point_size,
            point_shape="square",
            precision="float32",
        )
        self._mesh: Any = None
        if scene.mesh_vertices is not None:
            self._mesh = self._add_mesh(scene.mesh_colors)
        self._boxes: Any = None
        if scene.instance_ids.size:
            self._boxes = s.add_line_segments(
                "/instances/boxes", scene.box_edges, _BOX_COLOR, thickness=2.0, thickness_units="screen"
            )
        self._top_box: Any = None
        self._top_label: Any = None
        self._cameras = self._add_cameras(max_cameras)
        if scene.points.shape[0]:
            self._set_initial_camera()

    def _set_initial_camera(self) -> None:
        """Look at the map's median point from behind and above the first camera (or one corner without cameras)."""
        scene = self.scene
        center = np.median(scene.points, axis=0).astype(np.float64)
        extent = max(float(np.linalg.norm(scene.points.max(axis=0) - scene.points.min(axis=0))), 0.5)
        away = scene.poses[0, :3, 3] - center if scene.poses.shape[0] else np.array([0.7, 0.7, 0.0])
        away = away - scene.up * (away @ scene.up)  # horizontal direction from the map to the first camera
        if np.linalg.norm(away) < 1e-6:
            away = np.array([1.0, 0.0, 0.0]) if abs(scene.up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        away = away / np.linalg.norm(away)
        camera = self.server.initial_camera
        camera.look_at = tuple(center.tolist())
        camera.position = tuple((center + 0.8 * extent * away + 0.6 * extent * scene.up).tolist())
        camera.up = tuple(float(x) for x in scene.up)

    def _add_mesh(self, colors: np.ndarray | None) -> Any:
        import trimesh

        mesh = trimesh.Trimesh(
            vertices=self.scene.mesh_vertices, faces=self.scene.mesh_faces, vertex_colors=colors, process=False
        )
        visible = self._mesh.visible if getattr(self, "_mesh", None) is not None else True
        return self.server.scene.add_mesh_trimesh("/map/mesh", mesh, visible=visible)

    def _add_cameras(self, max_cameras: int) -> list[Any]:
        import viser.transforms as vtf

        s, poses, intr = self.server.scene, self.scene.poses, self.scene.intrinsics
        handles: list[Any] = []
        if poses.shape[0] == 0:
            return handles
        centers = poses[:, :3, 3].astype(np.float32)
        if centers.shape[0] > 1:
            segments = np.stack([centers[:-1], centers[1:]], axis=1)
            handles.append(s.add_line_segments("/cameras/path", segments, _CAMERA_COLOR, thickness=0.005))
        if max_cameras == 0 or not intr:
            return handles
        picks = np.unique(np.linspace(0, poses.shape[0] - 1, min(max_cameras, poses.shape[0])).round().astype(int))
        fov = 2.0 * math.atan(0.5 * float(intr["height"]) / float(intr["fy"]))
        aspect = float(intr["width"]) / float(intr["height"])
        wxyz = vtf.SO3.from_matrix(poses[picks, :3, :3]).wxyz  # (K, 4), batched
        for k, i in enumerate(picks.tolist()):
            handles.append(
                s.add_camera_frustum(
                    f"/cameras/frame_{i:06d}",
                    fov=fov,
                    aspect=aspect,
                    scale=0.05,
                    thickness=0.003,
                    color=_CAMERA_COLOR,
                    wxyz=wxyz[k],
                    position=poses[i, :3, 3],
                )
            )
        return handles

    # ------------------------------------------------------------------ GUI

    def _add_gui(self, title: str) -> None:
        g = self.server.gui
        self._title = title
        self.query_box = g.add_text("Query", "", hint="Type a text query; the map is recolored by relevance.")
        self.results = g.add_markdown(hits_markdown(None))
        self._summary = g.add_markdown(self._summary_text(title))
        with g.add_folder("Layers"):
            show_points = g.add_checkbox("Points", True)
            show_mesh = g.add_checkbox("Mesh", self._mesh is not None, disabled=self._mesh is None)
            self._show_mesh = show_mesh
            show_boxes = g.add_checkbox("Boxes", True)
            show_cameras = g.add_checkbox("Cameras", True)
        reset = g.add_button("Clear query")

        @self.query_box.on_update
        def _(_: Any) -> None:
            self._schedule_query()

        @show_points.on_update
        def _(_: Any) -> None:
            self._points.visible = show_points.value

        @show_mesh.on_update
        def _(_: Any) -> None:
            with self._lock:  # _show_locked may be swapping the mesh handle
                self._set_mesh_visible_locked(bool(show_mesh.value))

        @show_boxes.on_update
        def _(_: Any) -> None:
            if self._boxes is not None:
                self._boxes.visible = show_boxes.value

        @show_cameras.on_update
        def _(_: Any) -> None:
            for handle in self._cameras:
                handle.visible = show_cameras.value

        @reset.on_click
        def _(_: Any) -> None:
            self.query_box.value = ""
            self.clear_query()

    def _summary_text(self, title: str) -> str:
        scene = self.scene
        return (
            f"**{title}**: {scene.points.shape[0]} leaf voxels ({scene.color_source} colors), "
            f"{scene.instance_ids.size} instances, {scene.poses.shape[0]} cameras"
        )

    def add_field(self, colors: np.ndarray | None, with_mesh: bool = True) -> bool:
        """Show the field's part once it is ready: its colors on the points, and its mesh (from the mapper).

        For a viewer started on a scene without them (``build_scene_data(..., with_field=False)``), so that it
        serves at once; a query shown meanwhile is shown again on the new layers.

        Args:
            colors: ``(N, 3)`` uint8 field colors of the scene's points (None: keep the points' colors).
            with_mesh: Also extract and add the field's mesh (:func:`o2vmap.viz.scene_data.add_mesh`).

        Returns:
            Whether a mesh was added.
        """
        from o2vmap.viz.scene_data import add_mesh

        scene = self.scene
        added = False
        if with_mesh and scene.mesh_vertices is None:
            staged = SceneData(**{**scene.__dict__})  # the mesh is extracted outside the lock
            added = add_mesh(self.mapper, staged)
        with self._lock:
            if colors is not None:
                scene.colors, scene.color_source = np.asarray(colors, np.uint8), "field"
                if not self._shown:
                    self._points.colors = scene.colors
                self._summary.content = self._summary_text(self._title)
            if added:
                scene.mesh_vertices, scene.mesh_faces = staged.mesh_vertices, staged.mesh_faces
                scene.mesh_colors, scene.mesh_leaves = staged.mesh_colors, staged.mesh_leaves
                self._mesh_colors = scene.mesh_colors
                self._mesh = self._add_mesh(scene.mesh_colors)  # shown
            if self._shown:
                self._show_locked(self._shown)
        if added:  # outside the lock: setting a checkbox may run its callback, which takes the lock
            self._show_mesh.disabled = False
            self._show_mesh.value = True
        return added

    def _schedule_query(self) -> None:
        """(Re)start the delay after a keystroke: only the text standing :attr:`query_delay` seconds is queried."""
        with self._timer_lock:
            if self._timer is not None:
                self._timer.cancel()
            self._timer = threading.Timer(self.query_delay, self._on_query_text)
            self._timer.daemon = True
            self._timer.start()

    def _on_query_text(self) -> None:
        """Answer the box's current text; serialised, so the last text typed is what stays shown."""
        with self._lock:
            text = self.query_box.value.strip()
            if text == self._shown:
                return
            if not text:
                self._clear_locked()
                return
            self._show_locked(text)

    def show_query(self, text: str) -> QueryView:
        """Answer a query and show it (recolor, list the best instances, highlight the top box).

        Args:
            text: The query.

        Returns:
            The query's view.

        Raises:
            ValueError: An empty query.
        """
        with self._lock:
            return self._show_locked(text.strip())

    def clear_query(self) -> None:
        """Back to the map's own colors, no highlighted instance."""
        with self._lock:
            self._clear_locked()

    def _show_locked(self, text: str) -> QueryView:
        view = query_view(self.mapper, self.scene, text, self.top_k)
        self._points.colors = view.point_colors
        if view.mesh_colors is not None:
            self._set_mesh_colors_locked(view.mesh_colors)
        self._highlight(view)
        self.results.content = hits_markdown(view)
        self.view, self._shown = view, text
        return view

    def _clear_locked(self) -> None:
        self._points.colors = self.scene.colors
        self._set_mesh_colors_locked(self.scene.mesh_colors)
        self._highlight(None)
        self.results.content = hits_markdown(None)
        self.view, self._shown = None, ""

    def _set_mesh_colors_locked(self, colors: np.ndarray | None) -> None:
        """Recolor the mesh: re-send it now when it is shown, else when it is next shown."""
        if self._mesh is None:
            return
        self._mesh_colors = colors
        if self._mesh.visible:
            self._mesh = self._add_mesh(colors)
            self._mesh_stale = False
        else:
            self._mesh_stale = True

    def _set_mesh_visible_locked(self, visible: bool) -> None:
        """Show or hide the mesh (the "Mesh" checkbox); showing it re-sends it when its colors changed meanwhile."""
        if self._mesh is None:
            return
        if visible and self._mesh_stale:
            self._mesh.visible = True  # _add_mesh keeps the visibility of the handle it replaces
            self._mesh = self._add_mesh(self._mesh_colors)
            self._mesh_stale = False
        self._mesh.visible = visible

    def _highlight(self, view: QueryView | None) -> None:
        for handle in (self._top_box, self._top_label):
            if handle is not None:
                handle.remove()
        self._top_box = self._top_label = None
        top = None if view is None else view.top
        if top is None:
            return
        lo, hi = np.asarray(top.extent_min, np.float32)[None], np.asarray(top.extent_max, np.float32)[None]
        s = self.server.scene
        self._top_box = s.add_line_segments(
            "/instances/top", box_edges(lo, hi), _TOP_COLOR, thickness=5.0, thickness_units="screen"
        )
        self._top_label = s.add_label(
            "/instances/top_label", f"#{top.id} {view.text} ({top.score:.2f})", position=tuple(hi[0].tolist())
        )

    # ------------------------------------------------------------------ lifetime

    def serve_forever(self) -> None:
        """Block until Ctrl-C, then stop the server."""
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def stop(self) -> None:
        """Stop the server (a typed query still waiting for its delay is dropped)."""
        with self._timer_lock:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
        self.server.stop()
