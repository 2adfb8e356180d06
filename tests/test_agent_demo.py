"""``o2vmap demo --agent-base-url URL``: the agent plans over the demo's map; its transcript lands in DIR/agent/."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("pybullet", reason="the demo builds a sim scene (pip install 'o2vmap[sim]')")

from o2vmap.cli import main  # noqa: E402
from scripted_endpoint import FakeEndpoint, user_text  # noqa: E402

TINY = ["--frames", "3", "--size", "48x36", "--segmenter", "gt", "--embedder", "oracle", "--semantic-every", "1"]
TINY += ["--render-size", "24x18", "--eval-every", "1"]


def _respond(body: dict) -> str:
    if "Steps so far: none yet" in user_text(body):
        steps = [
            {"step": "Go to the table", "objects": ["table"]},
            {"step": "Fetch the red fire truck", "objects": ["a red fire truck"]},
        ]
        return json.dumps({"steps": steps})
    return json.dumps({"done": True})


def test_demo_writes_an_agent_transcript(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    endpoint = FakeEndpoint(_respond)
    try:
        args = ["demo", "--out", str(out), *TINY, "--agent-base-url", endpoint.url, "--agent-model", "m"]
        assert main(args) == 0
    finally:
        endpoint.close()
    report = json.loads((out / "report.json").read_text())
    agent = report["agent"]
    assert agent["task"] == "put the mug on the tray" and agent["error"] is None
    assert agent["llm_calls"] == len(endpoint.requests) == 2 and agent["plan"] == ["Go to the table"]
    plan = json.loads((out / agent["plan_json"]).read_text())
    assert plan["done"] and plan["plan"][0]["objects"][0]["found"]
    transcript = (out / agent["transcript"]).read_text()
    assert "Task: put the mug on the tray" in transcript and "## Call 2 (expand, node 1)" in transcript
    assert "Fetch the red fire truck: absent from the map" in transcript
    assert "agent/transcript.md" in capsys.readouterr().out


def test_demo_agent_options_are_checked_before_mapping(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--out", str(tmp_path / "d"), *TINY, "--agent-base-url", "http://127.0.0.1:1/v1"]) == 1
    assert "model missing" in capsys.readouterr().err
    assert not (tmp_path / "d" / "scene").exists()
