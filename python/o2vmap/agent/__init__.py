"""The map as tools for LLM agents.

- :mod:`o2vmap.agent.tools`: :class:`~o2vmap.agent.tools.MapTools`, plain methods over a loaded mapper returning
  JSON-able dicts (``list_objects``, ``query_objects``, ``locate``, ``render_view``, ``map_info``, ``annotations``).
- :mod:`o2vmap.agent.viewpoint`: look-at, rigid-pose checks, a camera pose that frames an object.
- :mod:`o2vmap.agent.planner`: candidate steps of a task from an OpenAI-compatible LLM, ranked by the map; the
  endpoint config and the reply parsing.
- :mod:`o2vmap.agent.tree_search`: the grounded tree search (best-first, beam, call budget, pruning on absent objects
  with feedback to the LLM).
- :mod:`o2vmap.agent.refine`: online memory refinement (render an object's view, caption it with a vision model, keep
  the caption as an annotation); :mod:`o2vmap.agent.memory`: the annotations, in the run folder and in queries.
- :mod:`o2vmap.agent.transcript`: an agent session written as a transcript (``o2vmap demo --agent-base-url``).
- :mod:`o2vmap.agent.mcp_server`: the Model Context Protocol server (needs ``pip install 'o2vmap[agent]'``); the
  only module here that imports ``mcp``.
"""
