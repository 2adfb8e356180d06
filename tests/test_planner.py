"""The planner: requests to a scripted OpenAI-compatible endpoint on 127.0.0.1, ranking against a tiny sim map,
malformed replies (steps and tree-search expansions), unreachable / silent endpoints, no network call when
unconfigured, and the ``plan`` command and MCP tool (the tree search at depth 1 here; deeper in test_tree_search.py).
"""

from __future__ import annotations

import json
import socket
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")

from agent_run import build_run, known_object  # noqa: E402
from o2vmap import cli  # noqa: E402
from o2vmap.agent.chat import ChatEndpointError  # noqa: E402
from o2vmap.agent.planner import (  # noqa: E402
    CandidateStep,
    Planner,
    PlannerConfig,
    PlannerNotConfiguredError,
    PlanReplyError,
    parse_steps,
)
from o2vmap.agent.tools import MapTools  # noqa: E402
from scripted_endpoint import FakeEndpoint  # noqa: E402

ABSENT = "a red fire truck"  # nothing like it in the tabletop sim


@pytest.fixture
def endpoint() -> Iterator[FakeEndpoint]:
    server = FakeEndpoint()
    yield server
    server.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return build_run(tmp_path_factory)


@pytest.fixture(scope="module")
def tools(run: tuple[Path, Path]) -> MapTools:
    return MapTools.from_run(run[1])


def _steps(name: str) -> str:
    return json.dumps(
        {
            "steps": [
                {"step": f"Look for {ABSENT} in the garage", "objects": [ABSENT]},
                {"step": f"Carry the {name} to the table", "objects": [name, "table"]},
                {"step": f"Pick up the {name}", "objects": [name]},
            ]
        }
    )


def test_plan_sends_the_task_and_ranks_steps_by_the_map(
    endpoint: FakeEndpoint, tools: MapTools, run: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    name, _ = known_object(run[0])
    monkeypatch.setenv("O2V_TEST_API_KEY", "sk-test")
    config = PlannerConfig(base_url=endpoint.url + "/", model="test-model", api_key_env="O2V_TEST_API_KEY")
    endpoint.answer(_steps(name))
    task = f"tidy up the {name}"
    plan = Planner(config, tools).plan(task)
    # the request
    (request,) = endpoint.requests
    assert request["path"] == "/v1/chat/completions"
    assert request["headers"]["Authorization"] == "Bearer sk-test"
    assert request["body"]["model"] == "test-model"
    system, user = request["body"]["messages"]
    assert system["role"] == "system" and '"steps"' in system["content"] and '"objects"' in system["content"]
    assert user == {"role": "user", "content": f"Task: {task}"}
    # the ranking: recomputed from the map's own answers
    where = {n: tools.locate(n) for n in (ABSENT, name, "table")}
    assert not where[ABSENT]["found"] and where[name]["found"]
    steps = {s["step"]: s for s in plan["steps"]}
    for step in json.loads(_steps(name))["steps"]:
        got = steps[step["step"]]
        mean = sum(where[o]["relevancy"] for o in step["objects"]) / len(step["objects"])
        assert got["score"] == pytest.approx(mean, abs=1e-6)
        assert got["grounded"] == all(where[o]["found"] for o in step["objects"])
        assert [o["object_id"] for o in got["objects"]] == [where[o]["object_id"] for o in step["objects"]]
    order = sorted(plan["steps"], key=lambda s: (not s["grounded"], -s["score"], s["llm_rank"]))
    assert plan["steps"] == order and [s["rank"] for s in plan["steps"]] == [1, 2, 3]
    assert plan["steps"][0]["grounded"] and plan["steps"][-1]["missing"] == [ABSENT]
    assert plan["task"] == task and plan["model"] == "test-model"


def test_no_api_key_is_sent_unless_its_variable_is_named(
    endpoint: FakeEndpoint, tools: MapTools, run: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    name, _ = known_object(run[0])
    monkeypatch.setenv("OPENAI_API_KEY", "sk-must-not-leak")
    default = PlannerConfig(base_url=endpoint.url, model="m")
    assert default.api_key_env is None and default.api_key() is None
    endpoint.answer(_steps(name))
    Planner(default, tools).plan(f"tidy up the {name}")
    assert "Authorization" not in endpoint.requests[-1]["headers"]  # the environment's key stays home
    named = PlannerConfig(base_url=endpoint.url, model="m", api_key_env="OPENAI_API_KEY")
    endpoint.answer(_steps(name))
    Planner(named, tools).plan(f"tidy up the {name}")
    assert endpoint.requests[-1]["headers"]["Authorization"] == "Bearer sk-must-not-leak"
    unset = PlannerConfig(base_url=endpoint.url, model="m", api_key_env="O2V_TEST_UNSET_KEY")
    monkeypatch.delenv("O2V_TEST_UNSET_KEY", raising=False)
    with pytest.raises(ValueError, match="^api_key_env: .*O2V_TEST_UNSET_KEY"):
        Planner(unset, tools).plan("anything")
    assert len(endpoint.requests) == 2  # refused before sending


def test_reply_parsing_accepts_fences_prose_and_variants() -> None:
    fenced = (
        'Here is the plan:\n```json\n{"steps": [{"step": " Open the fridge ", "objects": ["fridge", "Fridge "]}]}\n```'
    )
    assert parse_steps(fenced) == [CandidateStep("Open the fridge", ("fridge", "Fridge"))]
    prose = 'Sure! {"steps": [{"step": "Sit down", "key_objects": "chair"}]} Good luck.'
    assert parse_steps(prose) == [CandidateStep("Sit down", ("chair",))]
    bare = json.dumps([{"step": f"step {i}", "objects": ["a", "b", "c", "a"]} for i in range(9)])
    parsed = parse_steps(bare, max_steps=3, max_objects=2)
    assert [s.step for s in parsed] == ["step 0", "step 1", "step 2"] and parsed[0].objects == ("a", "b")


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        ("Sorry, I cannot help with that.", "not JSON"),
        ("", "empty reply"),
        ('{"plan": "go"}', "non-empty 'steps' list"),
        ('{"steps": []}', "non-empty 'steps' list"),
        ('{"steps": ["go to the kitchen"]}', "steps[0]: expected an object"),
        ('{"steps": [{"objects": ["mug"]}]}', "steps[0].step"),
        ('{"steps": [{"step": "a", "objects": ["x"]}, {"step": "b", "objects": [1, 2]}]}', "steps[1].objects"),
        ('{"steps": [{"step": "a"}]}', "steps[0].objects"),
    ],
)
def test_malformed_replies_give_clear_errors(content: str, fragment: str) -> None:
    with pytest.raises(PlanReplyError) as error:
        parse_steps(content)
    message = str(error.value)
    assert message.startswith("planner reply:") and fragment in message and repr(content[:20])[1:-1] in message


def test_malformed_reply_through_the_endpoint(endpoint: FakeEndpoint, tools: MapTools) -> None:
    config = PlannerConfig(base_url=endpoint.url, model="m")
    endpoint.answer("1. Open the fridge\n2. Take the milk")
    with pytest.raises(PlanReplyError, match="Open the fridge"):
        Planner(config, tools).plan("get milk")
    endpoint.replies.append((200, b'{"result": "not a chat completion"}'))
    with pytest.raises(ChatEndpointError, match="not a chat completion"):
        Planner(config, tools).plan("get milk")
    endpoint.replies.append((503, b"model is loading"))
    with pytest.raises(ChatEndpointError, match="HTTP 503.*model is loading"):
        Planner(config, tools).plan("get milk")


def test_unreachable_endpoint_is_a_clear_error() -> None:
    with socket.socket() as probe:  # a free port with nobody listening
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = PlannerConfig(base_url=f"http://127.0.0.1:{port}/v1", model="m", timeout_s=0.5)
    with pytest.raises(ChatEndpointError, match=r"base_url: cannot reach .*timeout 0.5 s"):
        Planner(config, tools=None).propose("get milk")


def test_reply_cut_short_is_a_clear_error() -> None:
    with socket.socket() as server:  # promises 1000 bytes, sends 10, hangs up: http.client.IncompleteRead
        server.bind(("127.0.0.1", 0))
        server.listen(1)

        def answer() -> None:
            connection, _ = server.accept()
            with connection:
                request = b""
                while b"\r\n\r\n" not in request:  # read the whole request, or closing would reset the connection
                    request += connection.recv(65536)
                head, body = request.split(b"\r\n\r\n", 1)
                length = int(
                    next(h.split(b":")[1] for h in head.split(b"\r\n") if h.lower().startswith(b"content-length"))
                )
                while len(body) < length:
                    body += connection.recv(65536)
                connection.sendall(b'HTTP/1.1 200 OK\r\nContent-Length: 1000\r\n\r\n{"choices"')

        thread = threading.Thread(target=answer, daemon=True)
        thread.start()
        config = PlannerConfig(base_url=f"http://127.0.0.1:{server.getsockname()[1]}/v1", model="m", timeout_s=5)
        with pytest.raises(ChatEndpointError, match=r"^base_url: .* sent a broken HTTP reply: IncompleteRead"):
            Planner(config, tools=None).propose("get milk")
        thread.join(timeout=5)


def test_silent_endpoint_times_out() -> None:
    with socket.socket() as silent:  # accepts connections (backlog) but never answers
        silent.bind(("127.0.0.1", 0))
        silent.listen(4)
        config = PlannerConfig(base_url=f"http://127.0.0.1:{silent.getsockname()[1]}", model="m", timeout_s=0.5)
        start = time.perf_counter()
        with pytest.raises(ChatEndpointError, match=r"within the timeout of 0.5 s"):
            Planner(config, tools=None).propose("get milk")
        assert time.perf_counter() - start < 5.0


def test_unconfigured_planner_makes_no_network_call(
    monkeypatch: pytest.MonkeyPatch, run: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    def no_network(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the network was used")

    monkeypatch.setattr(urllib.request, "urlopen", no_network)
    calls: list[Any] = []
    assert not PlannerConfig().configured
    with pytest.raises(PlannerNotConfiguredError, match="base_url, model"):
        Planner(PlannerConfig(), tools=None, chat=lambda *a, **k: calls.append(a) or "").plan("get milk")
    with pytest.raises(PlannerNotConfiguredError, match=r"\(model missing\)"):
        Planner(PlannerConfig(base_url="http://127.0.0.1:1/v1"), tools=None).plan("get milk")
    assert calls == []
    assert cli.main(["plan", str(run[1]), "get milk"]) == 1
    assert "--base-url, --model" in capsys.readouterr().err


def test_serve_mcp_planner_options() -> None:
    import argparse

    from o2vmap.commands.planner_options import add_planner_options, planner_config_from_args

    parser = argparse.ArgumentParser()
    add_planner_options(parser, prefix="planner-")
    args = parser.parse_args(["--planner-base-url", "http://h/v1", "--planner-model", "m", "--planner-timeout", "2"])
    config = planner_config_from_args(args, prefix="planner-")
    assert (config.base_url, config.model, config.timeout_s, config.configured) == ("http://h/v1", "m", 2.0, True)
    assert config.api_key_env is None  # no key unless named
    assert not planner_config_from_args(parser.parse_args([]), prefix="planner-").configured
    named = parser.parse_args(["--planner-api-key-env", "MY_KEY"])
    assert planner_config_from_args(named, prefix="planner-").api_key_env == "MY_KEY"


@pytest.mark.parametrize(
    ("config", "field"),
    [
        (PlannerConfig(base_url="ftp://host/v1", model="m"), "base_url"),
        (PlannerConfig(base_url="http://host/v1", model="m", timeout_s=0), "timeout_s"),
        (PlannerConfig(base_url="http://host/v1", model="m", max_steps=0), "max_steps"),
    ],
)
def test_bad_config_names_the_field(config: PlannerConfig, field: str) -> None:
    with pytest.raises(ValueError, match=f"^{field}:"):
        config.check()


def test_empty_task_is_refused_before_any_call(endpoint: FakeEndpoint) -> None:
    with pytest.raises(ValueError, match="^task:"):
        Planner(PlannerConfig(base_url=endpoint.url, model="m"), tools=None).plan("  ")
    assert endpoint.requests == []


def test_plan_command_at_depth_one_ranks_like_the_planner(
    endpoint: FakeEndpoint, tools: MapTools, run: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    name, _ = known_object(run[0])
    endpoint.answer(_steps(name))
    capsys.readouterr()
    task = f"tidy up the {name}"
    args = ["plan", str(run[1]), task, "--base-url", endpoint.url, "--model", "cli-model", "--depth", "1", "--json"]
    assert cli.main(args) == 0
    result = json.loads(capsys.readouterr().out)
    (request,) = endpoint.requests
    assert request["body"]["model"] == "cli-model" and result["llm_calls"] == 1
    # depth 1 is the one-level ranking: the children in rank order, the absent one pruned, the best one the plan
    endpoint.answer(_steps(name))
    ranked = Planner(PlannerConfig(base_url=endpoint.url, model="m"), tools).plan(task)["steps"]
    children = result["tree"]["children"]
    assert [c["step"] for c in children] == [s["step"] for s in ranked]
    assert [c["score"] for c in children] == [s["score"] for s in ranked]
    assert [c["status"] for c in children] == ["leaf", "leaf", "pruned"] and ABSENT in children[2]["pruned"]
    assert [s["step"] for s in result["plan"]] == [ranked[0]["step"]]
    assert result["plan"][0]["objects"][0]["id"] == ranked[0]["objects"][0]["object_id"]


def test_plan_is_an_mcp_tool_only_when_configured(
    endpoint: FakeEndpoint, tools: MapTools, run: tuple[Path, Path]
) -> None:
    pytest.importorskip("mcp", reason="the MCP server needs the mcp SDK (pip install 'o2vmap[agent]')")
    import anyio
    from mcp import Client

    from o2vmap.agent.mcp_server import build_server

    name, _ = known_object(run[0])
    configured = Planner(PlannerConfig(base_url=endpoint.url, model="m"), tools)

    async def exchange() -> tuple[set[str], set[str], Any, Any]:
        async with Client(build_server(tools, Planner(PlannerConfig(), tools))) as client:
            without = {t.name for t in (await client.list_tools()).tools}
        async with Client(build_server(tools, configured)) as client:
            with_plan = {t.name for t in (await client.list_tools()).tools}
            endpoint.answer(_steps(name))
            endpoint.answer('{"done": true}')
            endpoint.answer('{"done": true}')
            good = await client.call_tool("plan", {"task": f"tidy up the {name}"})
            endpoint.answer("no JSON here")
            bad = await client.call_tool("plan", {"task": "anything"})
        return without, with_plan, good, bad

    without, with_plan, good, bad = anyio.run(exchange)
    assert "plan" not in without and with_plan == without | {"plan"}
    assert not good.is_error and good.structured_content["plan"][0]["objects"][0]["found"]
    # depth 3, beam 2 by default: the root's reply, then each kept child's, which says the task is done
    assert good.structured_content["llm_calls"] == 3 and good.structured_content["done"]
    assert [c["status"] for c in good.structured_content["tree"]["children"]] == ["done", "done", "pruned"]
    assert bad.is_error and "planner reply: not JSON" in bad.content[0].text


def test_expansion_replies_done_refine_and_errors() -> None:
    from o2vmap.agent.planner import Expansion, RefineRequest, parse_expansion

    assert parse_expansion('{"done": true}') == Expansion((), True, ())
    assert parse_expansion('{"done": true, "steps": []}').done
    reply = {
        "steps": [{"step": "Read the sign", "objects": ["sign"]}],
        "refine": [
            {"object": " sign ", "question": "what does it say?"},
            {"object": "sign", "question": "what does it say?"},
        ],
    }
    parsed = parse_expansion(json.dumps(reply))
    assert parsed.steps == (CandidateStep("Read the sign", ("sign",)),) and not parsed.done
    assert parsed.refine == (RefineRequest("sign", "what does it say?"),)  # duplicates merged
    assert parse_expansion('{"steps": [{"step": "a", "objects": ["x"]}], "refine": "tv"}').refine == (
        RefineRequest("tv"),
    )
    aliases = {
        "steps": [{"step": "a", "objects": ["x"]}],
        "refine": [{"object_id": 3}, {"text": "tv", "question": " "}],
    }
    assert parse_expansion(json.dumps(aliases)).refine == (RefineRequest(None, None, 3), RefineRequest("tv"))
    with pytest.raises(PlanReplyError, match=r"refine\[0\]\.object_id"):
        parse_expansion(json.dumps(aliases | {"refine": [{"object_id": -2}]}))
    many = {"steps": [{"step": "a", "objects": ["x"]}], "refine": [f"o{i}" for i in range(5)]}
    assert len(parse_expansion(json.dumps(many), max_refine=2).refine) == 2
    for content, fragment in [
        ('{"steps": []}', "non-empty 'steps' list (or \"done\": true)"),
        ('{"done": "yes", "steps": []}', "done: expected true or false"),
        ('{"steps": [{"step": "a", "objects": []}], "refine": [3]}', "refine[0]: expected an object"),
        ('{"steps": [{"step": "a", "objects": []}], "refine": [{"question": "?"}]}', "refine[0].object"),
        ('{"steps": [{"step": "a", "objects": []}], "refine": {"object": "tv", "question": 2}}', "refine[0].question"),
        ('{"steps": [{"step": "Go to the ta', "cut short?"),
        ('"just a text"', "expected a JSON object"),
    ]:
        with pytest.raises(PlanReplyError, match="^planner reply: ") as error:
            parse_expansion(content)
        assert fragment in str(error.value), (content, str(error.value))
