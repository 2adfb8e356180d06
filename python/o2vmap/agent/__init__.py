"""The map as tools for LLM agents.

- :mod:`o2vmap.agent.tools`: :class:`~o2vmap.agent.tools.MapTools`, plain methods over a loaded mapper returning
  JSON-able dicts (``list_objects``, ``query_objects``, ``locate``, ``render_view``, ``map_info``).
- :mod:`o2vmap.agent.viewpoint`: look-at, rigid-pose checks, a camera pose that frames an object.
- :mod:`o2vmap.agent.planner`: candidate steps of a task from an OpenAI-compatible LLM, ranked by the map.
- :mod:`o2vmap.agent.mcp_server`: the Model Context Protocol server (needs ``pip install 'o2vmap[agent]'``); the
  only module here that imports ``mcp``.
"""
