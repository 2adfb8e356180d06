"""``o2vmap view RUN_DIR [--port P] [--host H]``: a local web viewer (viser) of a saved run.

It shows the leaf voxels as points (the field's colors), the field's mesh, the instance boxes and the camera
trajectory (it serves at once, the points gray by height, and adds the field's colors and mesh when the field is
built, seconds later); a text box answers queries: the map is recolored by relevance, the best instances are listed (id,
score, centroid) and the top instance's box is highlighted. Needs the ``viewer`` extra
(``pip install 'o2vmap[viewer]'``).
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path
from typing import Any

from o2vmap.io.run_access import load_run_for_queries

VIEWER_EXTRA = "pip install 'o2vmap[viewer]'"
"""How to install what the viewer needs (named in the error when viser is missing)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap view``."""
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run folder written by 'o2vmap map'")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument(
        "--port", type=int, default=8080, metavar="P", help="port (default 8080; 0: any free port; busy: the next)"
    )
    parser.add_argument("--top-k", type=int, default=5, metavar="K", help="instances listed per query (default 5)")
    parser.add_argument("--query", default=None, metavar="TEXT", help="answer this query at start")
    parser.add_argument("--no-mesh", action="store_true", help="do not extract the field's mesh (faster start)")


def run(args: argparse.Namespace) -> int:
    """Serve the viewer until Ctrl-C; returns the exit code."""
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: expected 0..65535, got {args.port}")
    if args.top_k < 1:
        raise ValueError(f"--top-k: expected >= 1, got {args.top_k}")
    if args.query is not None and not args.query.strip():
        raise ValueError("--query: the query is empty")
    try:
        import viser  # noqa: F401
    except ImportError as exc:
        raise RuntimeError(f"view: the viewer needs viser, which is not installed ({VIEWER_EXTRA})") from exc
    from o2vmap.viz.scene_data import build_scene_data
    from o2vmap.viz.viewer import MapViewer

    mapper, info = load_run_for_queries(args.run_dir)
    # serve at once with the points gray by height; the field (seconds to build) colors them and adds its mesh after
    scene = build_scene_data(mapper, info, with_field=False)
    viewer = MapViewer(mapper, scene, host=args.host, port=args.port, top_k=args.top_k, title=str(args.run_dir))
    if args.query is not None:
        viewer.show_query(args.query)
    print(f"o2vmap view: serving {args.run_dir} at {viewer.url} (Ctrl-C to stop)", flush=True)
    if mapper.config.field.enabled:
        threading.Thread(target=_add_field, args=(mapper, viewer, not args.no_mesh), daemon=True).start()
    viewer.serve_forever()
    return 0


def _add_field(mapper: Any, viewer: Any, with_mesh: bool) -> None:
    """Build the field, then show its colors and mesh in the running viewer (a failure is printed, not raised)."""
    start = time.perf_counter()
    try:
        colors = mapper.field_colors(viewer.scene.points)
        added = viewer.add_field(colors, with_mesh=with_mesh)
    except Exception as exc:  # the viewer keeps serving the map without the field's part
        print(f"o2vmap view: the field could not be shown: {exc}", flush=True)
        return
    mesh = f" and mesh ({len(viewer.scene.mesh_vertices)} vertices)" if added else ""
    print(f"o2vmap view: field colors{mesh} added after {time.perf_counter() - start:.1f} s", flush=True)
