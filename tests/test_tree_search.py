"""The grounded tree search against a scripted OpenAI-compatible endpoint on 127.0.0.1 and a tiny sim map.

The endpoint answers by the path of steps in the request (so the checks do not depend on an assumed order): the
expansion order is checked against the best-first rule, pruning and the feedback text against the map's own answers,
the call budget, malformed and cut-short replies, ``done``, refinements (the image sent is the rendered view), the
``plan`` command and the MCP tools. Features are SIMULATED (oracle embedder): this measures the search, not CLIP.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")

from agent_run import build_run  # noqa: E402
from o2vmap import cli  # noqa: E402
from o2vmap.agent.arguments import ToolArgumentError  # noqa: E402
from o2vmap.agent.chat import ChatEndpointError  # noqa: E402
from o2vmap.agent.planner import PlannerConfig, PlanReplyError  # noqa: E402
from o2vmap.agent.tools import MapTools  # noqa: E402
from o2vmap.agent.tree_search import SearchConfig, TreeSearch  # noqa: E402
from scripted_endpoint import CUT_SHORT, FakeEndpoint, image_of, is_vision, user_text  # noqa: E402

ABSENT = "a red fire truck"  # nothing like it in the tabletop sim
TEDDY, DUCK, TRAY = "teddy bear", "rubber duck", "tray"  # mapped within a few cm in the tiny run (agent_run.py)
CAPTION = "A world map is printed on it."


def _reply(*steps: tuple[str, list[str]], **extra: Any) -> str:
    return json.dumps({"steps": [{"step": s, "objects": o} for s, o in steps]} | extra)


SCRIPT: dict[tuple[str, ...], str] = {
    (): _reply(
        ("Pick up the teddy bear", [TEDDY]),
        ("Fetch the red fire truck", [ABSENT]),
        ("Pick up the rubber duck", [DUCK]),
        ("Carry the bear on the tray", [TEDDY, TRAY]),
    ),
    ("Pick up the rubber duck",): _reply(("Carry the duck to the tray", [TRAY]), ("Drive the fire truck", [ABSENT])),
    ("Pick up the teddy bear",): _reply(("Carry the bear to the tray", [TRAY]), ("Put the bear by the duck", [DUCK])),
}
"""Replies by path; any other path gets :data:`DEFAULT`."""
DEFAULT = _reply(("Put it on the tray", [TRAY]), ("Put it next to the duck", [DUCK]))


def _path(body: dict[str, Any]) -> tuple[str, ...]:
    """The steps so far of an expansion request (the numbered lines of its user message)."""
    return tuple(re.findall(r"^\d+\. (.*?) \[map: ", user_text(body), re.MULTILINE))


def _responder(script: dict[tuple[str, ...], str], default: str = DEFAULT) -> Callable[[dict[str, Any]], str]:
    def respond(body: dict[str, Any]) -> str:
        if is_vision(body):
            return CAPTION
        return script.get(_path(body), default)

    return respond


class _Endpoint:
    """A scripted endpoint as a context manager."""

    def __init__(self, script: dict[tuple[str, ...], str], default: str = DEFAULT) -> None:
        self.server = FakeEndpoint(_responder(script, default))

    def __enter__(self) -> FakeEndpoint:
        return self.server

    def __exit__(self, *args: Any) -> None:
        self.server.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return build_run(tmp_path_factory)


@pytest.fixture(scope="module")
def tools(run: tuple[Path, Path]) -> MapTools:
    return MapTools.from_run(run[1])


@pytest.fixture
def endpoint() -> Iterator[FakeEndpoint]:
    server = FakeEndpoint(_responder(SCRIPT))
    yield server
    server.close()


@pytest.fixture
def fresh_run(run: tuple[Path, Path], tmp_path: Path) -> Path:
    """A copy of the run folder (refinements write annotations into it)."""
    return Path(shutil.copytree(run[1], tmp_path / "run"))


def _config(endpoint: FakeEndpoint) -> PlannerConfig:
    return PlannerConfig(base_url=endpoint.url, model="test-model")


def _nodes(tree: dict[str, Any]) -> list[dict[str, Any]]:
    out, stack = [], [tree]
    while stack:
        node = stack.pop()
        out.append(node)
        stack.extend(node["children"])
    return sorted(out, key=lambda n: n["id"])


def _path_of(nodes: list[dict[str, Any]], node: dict[str, Any]) -> tuple[str, ...]:
    parent = {c["id"]: n for n in nodes for c in n["children"]}
    steps = []
    while node["id"] in parent:
        steps.append(node["step"])
        node = parent[node["id"]]
    return tuple(reversed(steps))


def _true_centers(scene: Path) -> dict[str, np.ndarray]:
    objects = json.loads((scene / "gt" / "objects.json").read_text())
    return {o["class"]: 0.5 * (np.array(o["aabb_min"]) + np.array(o["aabb_max"])) for o in objects.values()}


def test_three_levels_beam_two_within_budget_grounded_and_pruned(
    endpoint: FakeEndpoint, tools: MapTools, run: tuple[Path, Path]
) -> None:
    search = SearchConfig(depth=3, beam=2, budget=9)
    result = TreeSearch(_config(endpoint), tools, search).search("tidy up the toys")
    # the budget: every call counted, none beyond it; 6 expansions: the root, its 2 kept children, and their 1 + 2
    # kept children (one of the duck's two proposals is pruned)
    assert result["llm_calls"] == len(endpoint.requests) == 6 <= 9 and result["calls"] == {"expand": 6, "vision": 0}
    nodes = _nodes(result["tree"])
    # the plan: three steps whose objects resolve to instances within 20 cm of the objects' true positions
    truth = _true_centers(run[0])
    assert len(result["plan"]) == 3
    for step in result["plan"]:
        for obj in step["objects"]:
            assert obj["found"] and obj["id"] is not None and obj["relevancy"] > 0.5
            assert set(obj) >= {"text", "id", "centroid", "relevancy", "found"}
            assert np.linalg.norm(np.array(obj["centroid"]) - truth[obj["text"]]) < 0.20, obj
            assert obj["id"] == tools.locate(obj["text"])["object_id"]
    # the plan ends at the deepest node of the highest path score
    leaves = [n for n in nodes if n["status"] == "leaf"]
    best = max(leaves, key=lambda n: (n["path_score"], -n["id"]))
    assert tuple(s["step"] for s in result["plan"]) == _path_of(nodes, best)
    # the branch whose object the scene does not contain is pruned, with the reason
    pruned = [n for n in nodes if n["status"] == "pruned"]
    assert {n["step"] for n in pruned} == {"Fetch the red fire truck", "Drive the fire truck"}
    assert all(n["pruned"].startswith("absent from the map: ") and ABSENT in n["pruned"] for n in pruned)
    assert all(not n["children"] and n["llm_call"] is None for n in pruned)
    # beam 2: of the root's three grounded steps, the best two are kept, the third is beyond the beam
    root_children = result["tree"]["children"]
    grounded = [c for c in root_children if c["status"] != "pruned"]
    assert [c["status"] for c in grounded] == ["expanded", "expanded", "beyond_beam"]
    assert [c["score"] for c in grounded] == sorted((c["score"] for c in grounded), reverse=True)
    for node in nodes:
        assert len([c for c in node["children"] if c["status"] not in ("pruned", "beyond_beam")]) <= 2
        assert node["depth"] <= 3 and (node["status"] != "expanded" or node["depth"] < 3)


def test_expansion_order_is_best_first(endpoint: FakeEndpoint, tools: MapTools) -> None:
    result = TreeSearch(_config(endpoint), tools, SearchConfig(depth=3, beam=2)).search("tidy up the toys")
    nodes = _nodes(result["tree"])
    by_call = sorted((n for n in nodes if n["llm_call"] is not None), key=lambda n: n["llm_call"])
    assert [n["llm_call"] for n in by_call] == list(range(1, len(by_call) + 1))
    # each request carried the path of the node it expanded
    assert [_path(b) for b in endpoint.bodies()] == [_path_of(nodes, n) for n in by_call]
    parent = {c["id"]: n for n in nodes for c in n["children"]}
    for node in by_call[1:]:
        # the open nodes when this call was made: children of nodes expanded earlier, not yet expanded themselves
        open_nodes = [
            n
            for n in nodes
            if n["id"] in parent
            and parent[n["id"]]["llm_call"] is not None
            and parent[n["id"]]["llm_call"] < node["llm_call"]
            and n["status"] in ("expanded", "done", "failed", "unexpanded")
            and (n["llm_call"] is None or n["llm_call"] >= node["llm_call"])
        ]
        best = max(open_nodes, key=lambda n: (round(n["path_score"], 5), -n["id"]))
        assert node["id"] == best["id"], (node, best)
    # concretely: the root's best child (the duck, relevancy above the bear's) went second, then the duck's child
    # (its path score, the mean of the duck's and the tray's, is above the bear's), before the bear at depth 1:
    # depth first where the map's grounding is better, unlike a breadth-first order
    duck, bear, tray = (tools.locate(n)["relevancy"] for n in (DUCK, TEDDY, TRAY))
    assert duck > bear and (duck + tray) / 2 > bear
    paths = [_path(b) for b in endpoint.bodies()]
    assert paths[:4] == [
        (),
        ("Pick up the rubber duck",),
        ("Pick up the rubber duck", "Carry the duck to the tray"),
        ("Pick up the teddy bear",),
    ]


def test_absence_is_fed_back_with_the_nearest_instances(endpoint: FakeEndpoint, tools: MapTools) -> None:
    TreeSearch(_config(endpoint), tools, SearchConfig(depth=2, beam=2)).search("tidy up the toys")
    first, second = user_text(endpoint.bodies()[0]), user_text(endpoint.bodies()[1])
    assert "Not in the map" not in first and ABSENT not in first  # nothing was known to be absent yet
    assert "Not in the map" in second
    line = next(x for x in second.splitlines() if x.startswith(f'- "{ABSENT}"'))
    nearest = tools.query_objects(ABSENT, top_k=3)["results"]
    assert len(nearest) == 3 and all(not r["found"] for r in nearest)
    for r in nearest:  # each nearest instance by id and centroid, in the map's order
        assert f"instance {r['id']}" in line
        assert "(" + ", ".join(f"{v:.2f}" for v in r["centroid"]) + ")" in line
    positions = [line.index(f"instance {r['id']}") for r in nearest]
    assert positions == sorted(positions)
    # the labels named are ones the map itself grounds at that instance
    labels = re.findall(r'instance (\d+) "([^"]+)"', line)
    assert labels
    for ident, label in labels:
        assert tools.locate(label)["object_id"] == int(ident), (ident, label)
    # the step path of the second request carries the map's answer for its object
    duck = tools.locate(DUCK)
    assert f'"{DUCK}" = instance {duck["object_id"]}' in second and f"relevancy {duck['relevancy']:.3f}" in second


def test_budget_stops_the_search(endpoint: FakeEndpoint, tools: MapTools) -> None:
    result = TreeSearch(_config(endpoint), tools, SearchConfig(depth=3, beam=2, budget=3)).search("tidy up")
    assert result["llm_calls"] == len(endpoint.requests) == 3
    nodes = _nodes(result["tree"])
    unexpanded = [n for n in nodes if n["status"] == "unexpanded"]
    assert all("budget (3)" in n["pruned"] for n in unexpanded)
    assert [n["step"] for n in unexpanded] == ["Pick up the teddy bear"]  # best-first went down the duck's branch
    assert len(result["plan"]) == 3 and result["plan"][0]["step"] == "Pick up the rubber duck"


def test_refinements_count_against_the_budget(fresh_run: Path) -> None:
    script = {(): _reply(("Pick up the teddy bear", [TEDDY]), refine=[{"object": TRAY}, {"object": DUCK}])}
    tools = MapTools.from_run(fresh_run)
    with _Endpoint(script) as endpoint:
        config = _config(endpoint)
        result = TreeSearch(config, tools, SearchConfig(depth=2, beam=1, budget=2), vision=config).search("look")
    assert result["llm_calls"] == len(endpoint.requests) == 2 and result["calls"] == {"expand": 1, "vision": 1}
    first, second = result["tree"]["refinements"]
    assert first["text"] == CAPTION and first["object_id"] == tools.locate(TRAY)["object_id"]
    assert second == {"object": DUCK, "question": None, "skipped": "the call budget (2) was spent"}


def test_done_ends_the_branch_and_is_preferred(tools: MapTools) -> None:
    script = dict(SCRIPT) | {("Pick up the rubber duck",): json.dumps({"done": True, "steps": []})}
    with _Endpoint(script) as endpoint:
        result = TreeSearch(_config(endpoint), tools, SearchConfig(depth=3, beam=2)).search("pick up the duck")
    nodes = _nodes(result["tree"])
    (done,) = [n for n in nodes if n["status"] == "done"]
    assert done["step"] == "Pick up the rubber duck" and done["children"] == [] and done["llm_call"] is not None
    assert result["done"] and [s["step"] for s in result["plan"]] == ["Pick up the rubber duck"]
    assert not any(_path(b)[:1] == ("Pick up the rubber duck",) and len(_path(b)) > 1 for b in endpoint.bodies())


@pytest.mark.parametrize(
    ("bad", "fragment"),
    [
        ("Sure! Step one: pick up the duck.", "planner reply: not JSON"),
        ('{"steps": [{"step": "Carry the duck to the tr', "cut short?"),
        ('{"steps": [{"objects": ["tray"]}]}', "steps[0].step"),
        (CUT_SHORT, "sent a broken HTTP reply: IncompleteRead"),
    ],
)
def test_a_bad_reply_below_the_root_fails_that_node_only(tools: MapTools, bad: str, fragment: str) -> None:
    script = dict(SCRIPT) | {("Pick up the rubber duck",): bad}
    with _Endpoint(script) as endpoint:
        result = TreeSearch(_config(endpoint), tools, SearchConfig(depth=2, beam=2)).search("tidy up the toys")
    nodes = _nodes(result["tree"])
    (failed,) = [n for n in nodes if n["status"] == "failed"]
    assert failed["step"] == "Pick up the rubber duck" and fragment in failed["error"] and not failed["children"]
    assert result["llm_calls"] == 3 and len(result["plan"]) == 2  # the other branch went on
    assert result["plan"][0]["step"] == "Pick up the teddy bear"
    (entry,) = [t for t in result["transcript"] if t["node"] == failed["id"]]
    assert (entry["reply"] == bad) or (entry["reply"] is None and fragment in entry["error"])


def test_a_bad_reply_at_the_root_is_raised(tools: MapTools) -> None:
    with _Endpoint({(): "no JSON here"}) as endpoint:
        with pytest.raises(PlanReplyError, match="planner reply: not JSON"):
            TreeSearch(_config(endpoint), tools).search("tidy up")
        endpoint.cut_short()
        with pytest.raises(ChatEndpointError, match="IncompleteRead"):
            TreeSearch(_config(endpoint), tools).search("tidy up")


def test_deterministic_for_fixed_replies(tools: MapTools) -> None:
    results = []
    for _ in range(2):
        with _Endpoint(SCRIPT) as endpoint:
            results.append(TreeSearch(_config(endpoint), tools, SearchConfig(depth=3, beam=2)).search("tidy up"))
    assert json.dumps(results[0], sort_keys=True) == json.dumps(results[1], sort_keys=True)


@pytest.mark.parametrize(
    ("change", "named"),
    [({"depth": 0}, "depth"), ({"beam": 11}, "beam"), ({"budget": 0}, "budget"), ({"depth": 2.5}, "depth")],
)
def test_bad_search_values_are_refused_before_any_call(
    endpoint: FakeEndpoint, tools: MapTools, change: dict[str, Any], named: str
) -> None:
    with pytest.raises(ToolArgumentError, match=f"^{named}:"):
        TreeSearch(_config(endpoint), tools, SearchConfig(**change)).search("tidy up")
    with pytest.raises(ToolArgumentError, match="^task:"):
        TreeSearch(_config(endpoint), tools).search("   ")
    assert endpoint.requests == []


def test_a_refinement_grounds_what_the_features_cannot(run: tuple[Path, Path], fresh_run: Path) -> None:
    script = {
        (): _reply(
            ("Pick up the teddy bear", [TEDDY]), refine=[{"object": TRAY, "question": "what is printed on it?"}]
        ),
        ("Pick up the teddy bear",): _reply(("Put the bear on the world map", ["world map"])),
    }
    tools = MapTools.from_run(fresh_run)
    assert not tools.locate("world map")["found"]  # before: the features cannot ground it
    tray = tools.locate(TRAY)["object_id"]
    with _Endpoint(script, json.dumps({"done": True})) as endpoint:
        config = _config(endpoint)
        result = TreeSearch(config, tools, SearchConfig(depth=2, beam=1), vision=config).search("decorate")
    kinds = ["vision" if is_vision(b) else "expand" for b in endpoint.bodies()]
    assert kinds == ["expand", "vision", "expand"] and result["calls"] == {"expand": 2, "vision": 1}
    # the image sent is the rendered view of the tray
    sent = image_of(endpoint.bodies()[1])
    rendered = tools.render_view(object_id=tray)
    import cv2

    expected = cv2.imdecode(np.frombuffer(rendered.png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert sent.shape == expected.shape and np.array_equal(sent, expected)
    assert "what is printed on it?" in user_text(endpoint.bodies()[1])
    (refinement,) = result["tree"]["refinements"]
    assert refinement["object_id"] == tray and refinement["text"] == CAPTION and refinement["persisted"]
    # the caption is kept and reported, and the next step's object is grounded through it
    assert CAPTION in user_text(endpoint.bodies()[2])
    (world_map,) = result["plan"][1]["objects"]
    assert world_map["found"] and world_map["id"] == tray and world_map["matched"] == "annotation"
    assert MapTools.from_run(fresh_run).locate("world map")["object_id"] == tray  # kept in the run folder
    redacted = result["transcript"][1]["messages"][0]["content"][1]["image_url"]["url"]
    assert re.fullmatch(r"<image/png, \d+ bytes>", redacted)


def test_refine_requests_without_a_vision_endpoint_are_skipped(tools: MapTools) -> None:
    script = {(): _reply(("Pick up the teddy bear", [TEDDY]), refine=[TRAY])}
    with _Endpoint(script, json.dumps({"done": True})) as endpoint:
        result = TreeSearch(_config(endpoint), tools, SearchConfig(depth=2, beam=1)).search("look")
    assert result["tree"]["refinements"] == [
        {"object": TRAY, "question": None, "skipped": "no vision endpoint is configured"}
    ]
    assert not any(is_vision(b) for b in endpoint.bodies()) and result["llm_calls"] == 2


def test_plan_command_writes_plan_json(
    endpoint: FakeEndpoint, run: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "PLAN.json"
    args = ["plan", str(run[1]), "tidy up the toys", "--base-url", endpoint.url, "--model", "m"]
    args += ["--depth", "3", "--beam", "2", "--budget", "9", "--out", str(out)]
    assert cli.main(args) == 0
    printed = capsys.readouterr().out
    plan = json.loads(out.read_text())
    assert set(plan) >= {"plan", "tree", "llm_calls"} and plan["llm_calls"] == len(endpoint.requests) <= 9
    assert len(plan["plan"]) == 3 and all(o["found"] for s in plan["plan"] for o in s["objects"])
    assert plan["tree"]["task"] == "tidy up the toys" and plan["tree"]["children"]
    assert plan["plan"][0]["step"] in printed and "pruned: 2" in printed
    for bad, named in [(["--depth", "0"], "--depth:"), (["--budget", "-1"], "--budget:")]:
        assert cli.main(args[:7] + bad) == 1
        assert named in capsys.readouterr().err
    assert cli.main(args[:7] + ["--out", str(tmp_path / "nowhere" / "PLAN.json")]) == 1
    assert "--out: folder not found" in capsys.readouterr().err
    assert (run[1] / "annotations.json").exists() is False  # no refinement was asked: the run is untouched


def test_mcp_plan_refine_and_annotations_tools(fresh_run: Path, endpoint: FakeEndpoint) -> None:
    pytest.importorskip("mcp", reason="the MCP server needs the mcp SDK (pip install 'o2vmap[agent]')")
    import anyio
    from mcp import Client

    from o2vmap.agent.mcp_server import build_server
    from o2vmap.agent.planner import Planner

    tools = MapTools.from_run(fresh_run)
    tray = tools.locate(TRAY)["object_id"]
    config = _config(endpoint)

    async def exchange() -> dict[str, Any]:
        out: dict[str, Any] = {}
        async with Client(build_server(tools, Planner(PlannerConfig(), tools))) as client:
            out["bare"] = {t.name for t in (await client.list_tools()).tools}
        async with Client(build_server(tools, Planner(config, tools), config)) as client:
            listed = (await client.list_tools()).tools
            out["tools"] = {t.name: t for t in listed}
            out["plan"] = await client.call_tool("plan", {"task": "tidy up the toys", "depth": 2, "beam": 1})
            out["refine"] = await client.call_tool("refine", {"object_id": tray})
            out["annotations"] = await client.call_tool("annotations", {"object_id": tray})
            out["all"] = await client.call_tool("annotations", {})
            out["bad refine"] = await client.call_tool("refine", {"object_id": tray, "text": "tray"})
            out["bad depth"] = await client.call_tool("plan", {"task": "x", "depth": 0})
            out["bad id"] = await client.call_tool("annotations", {"object_id": 4242})
        return out

    out = anyio.run(exchange)
    assert "annotations" in out["bare"] and not {"plan", "refine"} & out["bare"]
    assert {"plan", "refine", "annotations"} <= set(out["tools"])
    assert set(out["tools"]["plan"].input_schema["properties"]) == {"task", "depth", "beam", "budget"}
    plan = out["plan"].structured_content
    assert not out["plan"].is_error and len(plan["plan"]) == 2 and plan["config"]["beam"] == 1
    assert not out["refine"].is_error and out["refine"].structured_content["text"] == CAPTION
    listed = out["annotations"].structured_content
    assert listed["count"] == 1 and listed["annotations"][0]["text"] == CAPTION
    assert "embedding" not in listed["annotations"][0] and out["all"].structured_content["count"] == 1
    assert out["bad refine"].is_error and "object_id, text: give exactly one" in out["bad refine"].content[0].text
    assert out["bad depth"].is_error and "depth:" in out["bad depth"].content[0].text
    assert out["bad id"].is_error and "object_id: no instance 4242" in out["bad id"].content[0].text
