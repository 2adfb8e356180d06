"""Run folders stay inside themselves and are checked whole: one row per fault, each with the error it must give.

Each row breaks a copy of the version-1 fixture (``tests/data/run_v1``) one way; :func:`load_mapper` must refuse it
with a :class:`RunFolderError` whose message names the key or file, and ``o2vmap query`` must print one
``o2vmap: error:`` line and exit 1 (no traceback). Then: temporary files of a save killed with SIGKILL are removed
by the next save; a write error names its file; Hypothesis mutates manifests (bounded here; ``O2V_FUZZ_EXAMPLES``
raises the count, e.g. ``O2V_FUZZ_EXAMPLES=5000 python3 -m pytest tests/test_run_folder.py -k fuzz``).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from o2vmap import cli
from o2vmap.io.atomic import atomic_write_bytes, temporary_files
from o2vmap.io.run_access import NoSegmenter
from o2vmap.io.run_folder import (
    FILE_PATTERNS,
    RunFolderError,
    load_mapper,
    read_run_info,
    remove_temporary_files,
    save_mapper,
)

FIXTURE = Path(__file__).parent / "data" / "run_v1"
MAP, FIELD = "map.g000002.o2vmap", "field.g000002.pt"
EXAMPLES = int(os.environ.get("O2V_FUZZ_EXAMPLES", "0"))
"""Hypothesis examples per property when set (the default runs are bounded below)."""

Fault = Callable[[Path, dict[str, Any]], Any]


def _copy(tmp: Path) -> tuple[Path, dict[str, Any]]:
    run = tmp / "run"
    shutil.copytree(FIXTURE, run)
    return run, json.loads((run / "manifest.json").read_text())


def _set(path: str, value: Any) -> Fault:
    """A fault setting the manifest's dotted ``path`` to ``value``."""

    def fault(run: Path, manifest: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node = manifest
        for key in parents:
            node = node[key]
        node[last] = value

    return fault


def _drop(path: str) -> Fault:
    """A fault removing the manifest's dotted ``path``."""

    def fault(run: Path, manifest: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node = manifest
        for key in parents:
            node = node[key]
        del node[last]

    return fault


def _other_folders_map(run: Path, manifest: dict[str, Any]) -> None:
    shutil.copytree(FIXTURE, run.parent / "other-run")  # a valid map with the same checksum, one folder over
    manifest["files"]["map"] = f"../other-run/{MAP}"


def _other_generation(run: Path, manifest: dict[str, Any]) -> None:
    shutil.copy(run / MAP, run / "map.g000001.o2vmap")
    manifest["files"]["map"] = "map.g000001.o2vmap"


def _own_map_by_absolute_path(run: Path, manifest: dict[str, Any]) -> None:
    manifest["files"]["map"] = str((run / MAP).resolve())


def _write_manifest_text(text: str) -> Fault:
    def fault(run: Path, manifest: dict[str, Any]) -> str:
        return text

    return fault


def _truncate(name: str, keep: int, drop_digest: str | None = None) -> Fault:
    def fault(run: Path, manifest: dict[str, Any]) -> None:
        (run / name).write_bytes((run / name).read_bytes()[:keep])
        if drop_digest:
            del manifest["sha256"][drop_digest]

    return fault


def _garbage(name: str, key: str) -> Fault:
    def fault(run: Path, manifest: dict[str, Any]) -> None:
        (run / name).write_bytes(b"not a map or a field" * 50)
        del manifest["sha256"][key]

    return fault


def _remove(name: str) -> Fault:
    def fault(run: Path, manifest: dict[str, Any]) -> None:
        (run / name).unlink()

    return fault


def _link_outside(run: Path, manifest: dict[str, Any]) -> None:
    outside = run.parent / "elsewhere.o2vmap"
    shutil.move(run / MAP, outside)
    (run / MAP).symlink_to(outside)


def _folder_as_map(run: Path, manifest: dict[str, Any]) -> None:
    (run / MAP).unlink()
    (run / MAP).mkdir()


def _no_field_named(run: Path, manifest: dict[str, Any]) -> None:
    del manifest["files"]["field"]
    del manifest["sha256"]["field"]


# (case, fault, what the error message must contain)
FAULTS: list[tuple[str, Fault, str]] = [
    # confinement: file names are plain names of their pattern, inside the folder
    ("absolute path", _set("files.map", "/etc/passwd"), "files.map: '/etc/passwd' is not a plain file name"),
    ("absolute path to its own map", _own_map_by_absolute_path, "files.map: .* is not a plain file name"),
    ("another folder's map", _other_folders_map, "files.map: '../other-run/map.g000002.o2vmap' is not a plain"),
    ("parent folder", _set("files.map", ".."), "files.map: '..' is not a plain file name"),
    ("sub folder", _set("files.field", f"sub/{FIELD}"), "files.field: .* is not a plain file name"),
    ("backslash path", _set("files.map", f"..\\{MAP}"), "files.map: .* is not a plain file name"),
    ("another generation's map", _other_generation, "files.map: expected 'map.g000002.o2vmap' \\(generation 2\\)"),
    ("field file as the map", _set("files.map", FIELD), "files.map: expected 'map.g000002.o2vmap'"),
    ("config file as the field", _set("files.field", "config.json"), "files.field: expected 'field.g000002.pt'"),
    ("unknown file key", _set("files.stats", "stats.jsonl"), "files.stats: unknown file key"),
    ("file name not a string", _set("files.map", 7), "files.map: expected a file name, got 7"),
    ("files not an object", _set("files", [MAP]), "files: expected an object"),
    ("no map named", _drop("files.map"), "files.map: missing"),
    # types and ranges of every field
    ("generation as text", _set("generation", "abc"), "generation: expected an integer >= 1, got 'abc'"),
    ("generation zero", _set("generation", 0), "generation: expected an integer >= 1, got 0"),
    ("generation as bool", _set("generation", True), "generation: expected an integer >= 1, got True"),
    ("generation as float", _set("generation", 2.0), "generation: expected an integer >= 1, got 2.0"),
    ("version as text", _set("version", "1"), "run format version '1', this o2vmap reads version 1"),
    ("version as bool", _set("version", True), "run format version True"),
    ("newer version", _set("version", 2), "run format version 2, this o2vmap reads version 1 \\(written by"),
    ("another format", _set("format", "nerfstudio"), "not an o2vmap run manifest"),
    ("manifest a list", _write_manifest_text("[1, 2]"), "not an o2vmap run manifest"),
    ("manifest not JSON", _write_manifest_text('{"format": '), "not valid JSON"),
    ("manifest not UTF-8", _write_manifest_text("\udcff"), "not valid JSON"),
    ("o2vmap version a number", _set("o2vmap_version", 1), "o2vmap_version: expected a string"),
    ("digests not an object", _set("sha256", "abc"), "sha256: expected an object"),
    ("digest not hex", _set("sha256.map", "xyz"), "sha256.map: expected 64 lowercase hex digits"),
    ("digest of no file", _set("sha256.stats", "0" * 64), "sha256.stats: expected a key of files"),
    ("stats lines negative", _set("stats_lines", -1), "stats_lines: expected an integer >= 0"),
    ("stats lines as text", _set("stats_lines", "4"), "stats_lines: expected an integer >= 0"),
    ("state not an object", _set("state", [4]), "state: expected an object"),
    ("frames as text", _set("state.frames_added", "4"), "state.frames_added: expected an integer >= 0, got '4'"),
    ("frames negative", _set("state.frames_added", -4), "state.frames_added: expected an integer >= 0"),
    ("frames missing", _drop("state.frames_added"), "state.frames_added: missing"),
    ("more semantic frames", _set("state.semantic_frames", 9), "state.semantic_frames: expected at most"),
    ("totals as text", _set("state.totals", {"total": "fast"}), "state.totals: expected an object of finite"),
    ("config not an object", _set("config", "cpu"), "config: expected an object"),
    ("config unknown key", _set("config.nope", 1), "config: .*nope"),
    ("config unknown backend", _set("config.perception.embedder", "nope"), "config: .*nope"),
    ("summary not an object", _set("summary", 3), "summary: expected an object"),
    ("run not an object", _set("run", "x"), "run: expected an object"),
    ("run dataset as text", _set("run.dataset", "elsewhere"), "run.dataset: expected null or an object"),
    ("run dataset path a number", _set("run.dataset", {"path": 3}), "run.dataset: expected null or an object"),
    ("run dataset format a number", _set("run.dataset.format", 3), "run.dataset.format: expected a string"),
    ("run frames malformed", _set("run.dataset.frames", "a:b"), "run.dataset.frames: --frames: expected A:B:S"),
    ("run class id not a number", _set("run.classes", {"mug": "mug"}), "run.classes: expected an object of"),
    ("run class name a number", _set("run.classes", {"1": 2}), "run.classes: expected an object of"),
    ("run intrinsics zero width", _set("run.intrinsics.width", 0), "run.intrinsics: expected width, height"),
    ("run intrinsics text focal", _set("run.intrinsics.fx", "x"), "run.intrinsics: expected width, height"),
    ("run position as text", _set("run.position", "x"), "run.position: expected an integer >= 0, got 'x'"),
    ("run position past the end", _set("run.position", 9), "run.position: expected at most run.total \\(4\\)"),
    # missing keys
    *[
        (f"no {key}", _drop(key), f"missing key '{key}'")
        for key in ("generation", "files", "sha256", "state", "config")
    ],
    # the files themselves
    ("map missing", _remove(MAP), f"{MAP}: missing \\(map file named by manifest.json\\)"),
    ("field missing", _remove(FIELD), f"{FIELD}: missing \\(field file named by manifest.json\\)"),
    ("map truncated", _truncate(MAP, 100), f"{MAP}: checksum mismatch"),
    ("map truncated, no digest", _truncate(MAP, 100, "map"), f"{MAP}: cannot load the map"),
    ("map garbage, no digest", _garbage(MAP, "map"), f"{MAP}: cannot load the map"),
    ("field garbage, no digest", _garbage(FIELD, "field"), f"{FIELD}: cannot load the field"),
    ("field truncated, no digest", _truncate(FIELD, 2000, "field"), f"{FIELD}: cannot load the field"),
    ("map links outside", _link_outside, f"{MAP}: links outside the run folder"),
    ("map is a folder", _folder_as_map, f"{MAP}: missing"),
    ("field enabled, none named", _no_field_named, "config.field.enabled is True but it names no field file"),
    ("field disabled, one named", _set("config.field.enabled", False), "config.field.enabled is False but it names"),
]


@pytest.mark.parametrize(("case", "fault", "message"), FAULTS, ids=[row[0] for row in FAULTS])
def test_a_broken_run_folder_gives_its_error(
    case: str, fault: Fault, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run, manifest = _copy(tmp_path)
    text = fault(run, manifest)
    (run / "manifest.json").write_text(
        text if isinstance(text, str) else json.dumps(manifest), errors="surrogateescape"
    )
    with pytest.raises(RunFolderError, match=message) as caught:
        load_mapper(run, segmenter=NoSegmenter())
    assert str(run) in str(caught.value)  # names the folder's manifest or file
    capsys.readouterr()
    assert cli.main(["query", str(run), "mug"]) == 1
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("o2vmap: error: "), err
    assert "Traceback" not in err


def test_the_unbroken_fixture_loads(tmp_path: Path) -> None:
    run, manifest = _copy(tmp_path)
    (run / "manifest.json").write_text(json.dumps(manifest))  # the rows above write the manifest the same way
    mapper, info = load_mapper(run, segmenter=NoSegmenter())
    assert info.generation == 2 and mapper.frames_added == 4 and mapper.query("rubber duck")[0].id == 5


def test_save_refuses_run_info_that_would_not_load(tmp_path: Path) -> None:
    run, _ = _copy(tmp_path)
    mapper, info = load_mapper(run, segmenter=NoSegmenter())
    with pytest.raises(RunFolderError, match="run.position: expected an integer >= 0"):
        save_mapper(mapper, run, run=info.run | {"position": -1})
    assert read_run_info(run).generation == info.generation  # nothing written
    assert sorted(p.name for p in run.glob("*.g*")) == [FIELD, MAP]


# ---------------------------------------------------------------------------------------------- interrupted saves

_KILLED_WRITE = """
import os, sys, time
from o2vmap.io.atomic import atomic_write_bytes

real_replace = os.replace

def stalled(src, dst, *args, **kwargs):
    print("stalled", flush=True)
    time.sleep(600)  # killed here: the temporary file is written, not yet renamed

os.replace = stalled
atomic_write_bytes(sys.argv[1], open(sys.argv[2], "rb").read())
"""


def _killed_save(run: Path) -> None:
    """Save the next generation's map in another process (the run folder's atomic write) and SIGKILL it once the
    temporary file is written, before it replaces the map (the moment a kill leaves a temporary file behind)."""
    env = os.environ | {"PYTHONPATH": os.pathsep.join(sys.path)}
    remove_temporary_files(run)  # what save_mapper does first
    args = [sys.executable, "-c", _KILLED_WRITE, str(run / "map.g000003.o2vmap"), str(run / MAP)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        line = proc.stdout.readline() if proc.stdout else b""
        assert line.strip() == b"stalled", (line, proc.stderr.read() if proc.stderr else b"")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def test_temporary_files_of_a_killed_save_are_removed_by_the_next_save(tmp_path: Path) -> None:
    run, _ = _copy(tmp_path)
    _killed_save(run)
    first = temporary_files(run)
    assert [target for _, target in first] == ["map.g000003.o2vmap"], first
    _killed_save(run)  # the second save removed the first one's leftover before it was killed in turn
    left = temporary_files(run)
    assert [target for _, target in left] == ["map.g000003.o2vmap"] and left[0][0] != first[0][0], left
    assert not first[0][0].exists()
    (run / ".notes.tmp").write_text("not ours")  # other files are never touched
    (run / "notes.txt.tmp").write_text("not ours either")
    # the folder still loads (the previous save is intact), and the next save tidies it
    mapper, info = load_mapper(run, segmenter=NoSegmenter())
    assert info.generation == 2 and mapper.query("rubber duck")[0].id == 5
    saved = save_mapper(mapper, run)
    assert saved.generation == 3 and temporary_files(run) == []
    assert (run / ".notes.tmp").is_file() and (run / "notes.txt.tmp").is_file()
    assert sorted(p.name for p in run.glob("*.g*")) == ["field.g000003.pt", "map.g000003.o2vmap"]
    assert load_mapper(run, segmenter=NoSegmenter())[0].query("rubber duck")[0].id == 5


def test_remove_temporary_files_takes_only_the_run_folders_own(tmp_path: Path) -> None:
    ours = [
        ".manifest.json.ab12_x.tmp",
        ".map.g000007.o2vmap.q9z.tmp",
        ".field.g000001.pt.k2.tmp",
        ".stats.jsonl.a.tmp",
    ]
    theirs = [".notes.md.ab12.tmp", "map.g000007.o2vmap.tmp", ".map.g000007.o2vmap.tmp", ".config.json.a b.tmp"]
    for name in ours + theirs:
        (tmp_path / name).write_text("x")
    removed = remove_temporary_files(tmp_path)
    assert sorted(p.name for p in removed) == sorted(ours)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(theirs)


def test_a_failed_write_names_its_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    """A write past the file size limit ("File too large", as on a full disk) names the file it was writing."""
    target = tmp_path / "map.g000001.o2vmap"
    target.write_bytes(b"old")
    code = textwrap.dedent(
        f"""
        import resource, signal, sys
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
        from o2vmap.io.atomic import atomic_write_bytes
        try:
            atomic_write_bytes({str(target)!r}, b"x" * 100000)
        except OSError as exc:
            print(exc.errno, str(exc))
        """
    )
    env = os.environ | {"PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    number, message = out.stdout.strip().split(" ", 1)
    assert int(number) == errno.EFBIG and str(target) in message and "File too large" in message, out
    assert target.read_bytes() == b"old" and temporary_files(tmp_path) == []
    # in this process: a folder that cannot be created
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OSError, match="cannot write .*file/sub/a.json"):
        atomic_write_bytes(blocker / "sub" / "a.json", b"{}")


# ---------------------------------------------------------------------------------------------- Hypothesis

_JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**62), 2**62)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=6,
)
_NAMES = st.one_of(
    st.sampled_from(
        [
            MAP,
            FIELD,
            "map.g000001.o2vmap",
            "map.g2.o2vmap",
            "map.g0000002.o2vmap",
            "field.g000002.o2vmap",
            "../run/" + MAP,
            "./" + MAP,
            "/etc/passwd",
            "",
            ".",
            "..",
            MAP + "\0",
            MAP + "/",
            "~/" + MAP,
        ]
    ),
    st.text(alphabet=st.sampled_from("map.gfield0123456789o2v/\\._~"), max_size=24),
)


def _paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key path of a JSON value (dict keys and list positions), the root excluded."""
    out: list[tuple[Any, ...]] = []
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else []
    for key, child in items:
        out.append((*prefix, key))
        out.extend(_paths(child, (*prefix, key)))
    return out


@st.composite
def manifests(draw: st.DrawFn, valid: dict[str, Any]) -> dict[str, Any]:
    """A valid manifest with one to three mutations: a value replaced (by any JSON or a file-name-like string),
    a key removed or a key added, anywhere in it; file-name keys are favoured."""
    manifest = json.loads(json.dumps(valid))
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(manifest)
        favoured = [p for p in paths if p[:1] in (("files",), ("generation",), ("sha256",), ("state",), ("version",))]
        path = draw(st.sampled_from(favoured) if favoured and draw(st.booleans()) else st.sampled_from(paths))
        *parents, last = path
        node = manifest
        for key in parents:
            node = node[key]
        action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if action == "delete" and isinstance(node, dict):
            del node[last]
        elif action == "add" and isinstance(node, dict):
            node[draw(st.sampled_from(["map", "field", "extra", "frames_added", "path"]))] = draw(_JSON | _NAMES)
        else:
            node[last] = draw(_NAMES if path[0] == "files" else _JSON | _NAMES)
    return manifest


VALID = json.loads((FIXTURE / "manifest.json").read_text())


@settings(max_examples=EXAMPLES or 300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(manifest=manifests(VALID))
def test_fuzz_manifests_are_checked_whole(manifest: dict[str, Any]) -> None:
    """A mutated manifest reads as a RunInfo only when it names plain files of its generation; else RunFolderError."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "manifest.json").write_text(json.dumps(manifest))
        try:
            info = read_run_info(root)
        except RunFolderError:
            return
        files = info.manifest["files"]
        assert "map" in files and set(files) <= set(FILE_PATTERNS)
        for key, name in files.items():
            match = FILE_PATTERNS[key].fullmatch(name)
            assert match and int(match.group(1)) == info.generation and (root / name).parent == root
        assert isinstance(info.frames_added, int) and not isinstance(info.frames_added, bool)
        assert info.frames_added >= 0 and info.stats_lines >= 0 and info.generation >= 1


@settings(max_examples=EXAMPLES or 25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(manifest=manifests(VALID))
def test_fuzz_mutated_run_folders_load_or_give_a_run_folder_error(manifest: dict[str, Any]) -> None:
    """Loading a folder with a mutated manifest gives a working mapper or a RunFolderError, nothing else."""
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        shutil.copytree(FIXTURE, run)
        (run / "manifest.json").write_text(json.dumps(manifest))
        try:
            mapper, info = load_mapper(run, segmenter=NoSegmenter())
        except RunFolderError as exc:
            assert str(run) in str(exc)
            return
        assert info.manifest["files"] == VALID["files"]  # only the real files load
        hits = mapper.query("rubber duck", top_k=2)
        assert hits and all(np.isfinite(h.score) for h in hits)


def test_fuzz_strategy_reaches_loads_and_refusals() -> None:
    """The manifest strategy makes both kinds: folders that load and every kind of refusal above."""
    kinds: set[str] = set()

    @settings(max_examples=150, deadline=None, database=None)
    @given(manifest=manifests(VALID))
    def probe(manifest: dict[str, Any]) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            (Path(tmp) / "manifest.json").write_text(json.dumps(manifest))
            try:
                read_run_info(tmp)
                kinds.add("read")
            except RunFolderError as exc:
                kinds.add("files" if "files." in str(exc) else "other refusal")

    probe()
    assert kinds == {"read", "files", "other refusal"}, kinds
