"""A torch module exported to ONNX once per machine and run with onnxruntime on the CPU.

The graph is exported into a cache folder (``onnx_cache_dir``, default ``$O2VMAP_CACHE/onnx`` or
``~/.cache/o2vmap/onnx``) under a name keyed by a digest of everything that shapes it: the module's weights,
the source files that define its forward pass, the torch and onnxruntime versions, the opset and the export
options. An int8 variant (onnxruntime's dynamic quantisation of the MatMul weights) is derived from the float
graph and cached next to it.

Robustness: every file is written to a temporary name and renamed (a crash never leaves half a graph), a
sidecar ``.sha256`` records the digest of the finished file, and a cached file whose digest does not match or
that onnxruntime cannot load is exported again instead of failing. The export itself is deterministic (same
inputs, same bytes). Sessions are shared per process (keyed by file and thread settings).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import tempfile
import threading
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from o2vmap.perception.cache import cache_dir
from o2vmap.perception.threads import session_options, session_threads

logger = logging.getLogger(__name__)

OPSET = 17
"""ONNX opset of every exported graph."""

_SESSIONS: dict[tuple[str, int], Any] = {}
_LOCK = threading.Lock()


def onnxruntime_available() -> bool:
    """True when onnxruntime can be imported."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def default_cache_dir() -> Path:
    """``$O2VMAP_CACHE/onnx`` or ``~/.cache/o2vmap/onnx``."""
    return cache_dir("onnx")


def module_digest(module: nn.Module, sources: Iterable[str | Path] = (), extra: Sequence[object] = ()) -> str:
    """A digest of a module's weights, the source files defining its graph and any extra settings.

    Args:
        module: The torch module (its ``state_dict``, names and values).
        sources: Python files whose code shapes the exported graph (a change there re-exports).
        extra: Other values that shape the graph (shapes, options), by their ``repr``.

    Returns:
        24 hex digits.
    """
    h = hashlib.blake2b(digest_size=12)
    h.update(f"torch {torch.__version__} opset {OPSET}".encode())
    for name, tensor in module.state_dict().items():
        h.update(name.encode())
        h.update(str(tuple(tensor.shape)).encode())
        h.update(tensor.detach().float().cpu().numpy().tobytes())
    for source in sources:
        h.update(Path(source).read_bytes())
    h.update(repr(tuple(extra)).encode())
    return h.hexdigest()


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def is_intact(path: Path) -> bool:
    """Whether a cached graph exists and matches the digest recorded when it was written."""
    side = _sidecar(path)
    if not path.is_file() or not side.is_file():
        return False
    try:
        return side.read_text().strip() == file_sha256(path)
    except OSError:
        return False


@contextlib.contextmanager
def _atomic_target(path: Path) -> Iterator[Path]:
    """A temporary path next to ``path``, renamed to it (with its sidecar digest) when the block succeeds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(suffix=".onnx", prefix=f".{path.stem}.", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    side_tmp = tmp.with_name(tmp.name + ".sha256")
    try:
        yield tmp
        side_tmp.write_text(file_sha256(tmp) + "\n")
        os.replace(tmp, path)  # graph first: a graph without a matching sidecar is re-exported, never trusted
        os.replace(side_tmp, _sidecar(path))
    finally:
        for leftover in (tmp, side_tmp):
            if leftover.exists():
                leftover.unlink()


def export_module(
    module: nn.Module,
    path: Path,
    example_inputs: tuple[torch.Tensor, ...],
    input_names: Sequence[str],
    output_names: Sequence[str],
    dynamic_axes: Mapping[str, Mapping[int, str]],
) -> None:
    """Export ``module`` to ``path`` (atomically, with its sidecar digest); deterministic for the same inputs."""
    with _atomic_target(path) as tmp:
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer warnings about shape constants (checked by the tests)
            torch.onnx.export(
                module.eval(),
                example_inputs,
                str(tmp),
                dynamo=False,
                opset_version=OPSET,
                do_constant_folding=True,
                input_names=list(input_names),
                output_names=list(output_names),
                dynamic_axes={k: dict(v) for k, v in dynamic_axes.items()},
            )


class _DropRootWarnings(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:  # quantize_dynamic's advice to pre-process the model
        return record.levelno > logging.WARNING


def quantize_int8(source: Path, path: Path) -> None:
    """Dynamic int8 quantisation of the MatMul/Gemm weights of ``source`` into ``path`` (atomic).

    Weights are uint8 (``QUInt8``): on x86 CPUs without VNNI, onnxruntime's u8s8 kernels can saturate, and its
    documentation advises u8u8 (or a reduced range) there; activations are quantised per call.
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    root = logging.getLogger()
    quiet = _DropRootWarnings()
    with _atomic_target(path) as tmp:
        root.addFilter(quiet)
        try:
            quantize_dynamic(
                str(source), str(tmp), weight_type=QuantType.QUInt8, op_types_to_quantize=["MatMul", "Gemm"]
            )
        finally:
            root.removeFilter(quiet)


def clear_sessions() -> None:
    """Forget the process's sessions (the next model built re-checks and reloads its cached file)."""
    with _LOCK:
        _SESSIONS.clear()


def _load_session(path: Path, threads: int) -> Any:
    import onnxruntime as ort

    return ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])


def cached_session(path: Path, make: Callable[[Path], None], threads: int) -> Any:
    """The process's session of a cached graph, (re-)making the file when it is missing, altered or unloadable.

    Args:
        path: Where the graph is cached.
        make: Writes the graph to the path it is given (atomically).
        threads: onnxruntime intra-op threads of the session.

    Raises:
        RuntimeError: If a freshly made graph cannot be loaded either.
        OSError: If the cache folder cannot be written.
    """
    key = (str(path), int(threads))
    with _LOCK:
        if key in _SESSIONS:
            return _SESSIONS[key]
        session = None
        if is_intact(path):
            try:
                session = _load_session(path, threads)
            except Exception as exc:  # onnxruntime's errors do not share a base class
                logger.warning("cached ONNX graph %s does not load (%s); exporting it again", path, exc)
        elif path.exists():
            logger.warning("cached ONNX graph %s does not match its recorded digest; exporting it again", path)
        if session is None:
            logger.info("exporting %s (once per machine)", path.name)
            make(path)
            try:
                session = _load_session(path, threads)
            except Exception as exc:
                raise RuntimeError(f"exported ONNX graph {path} does not load: {exc}") from exc
        _SESSIONS[key] = session
        return session


class OnnxModel:
    """A torch module as a cached onnxruntime session (CPU, fp32 or dynamic int8).

    Attributes:
        path: The cached graph file that is run.
        session: The onnxruntime ``InferenceSession``.
    """

    def __init__(
        self,
        module: nn.Module,
        name: str,
        example_inputs: tuple[torch.Tensor, ...],
        input_names: Sequence[str],
        output_names: Sequence[str],
        dynamic_axes: Mapping[str, Mapping[int, str]],
        *,
        sources: Iterable[str | Path] = (),
        cache_dir: str | Path | None = None,
        threads: int = 1,
        int8: bool = False,
    ) -> None:
        """Export (once per machine) and open the session.

        Args:
            module: The fp32 CPU module (put in eval mode for the export).
            name: File name stem in the cache folder.
            example_inputs: Inputs traced for the export.
            input_names: Names of the graph inputs, in ``forward`` order.
            output_names: Names of the graph outputs.
            dynamic_axes: Axes of variable size per input/output name.
            sources: Python files defining the forward pass (part of the cache key).
            cache_dir: Cache folder; None means :func:`default_cache_dir`.
            threads: onnxruntime intra-op threads.
            int8: Run the dynamically quantised graph.

        Raises:
            OSError: If the cache folder cannot be written.
            RuntimeError: If the exported graph cannot be loaded.
        """
        folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        extra = (
            tuple(input_names),
            tuple(output_names),
            sorted((k, sorted(v.items())) for k, v in dynamic_axes.items()),
        )
        extra += tuple((tuple(x.shape), str(x.dtype)) for x in example_inputs)
        digest = module_digest(module, sources, extra)
        float_path = folder / f"{name}_{digest}.onnx"

        def make_float(path: Path) -> None:
            export_module(module, path, example_inputs, input_names, output_names, dynamic_axes)

        self.input_names = tuple(input_names)
        self.int8 = int8
        if not int8:
            self.path = float_path
            self.session = cached_session(float_path, make_float, threads)
            return
        import onnxruntime as ort

        self.path = folder / f"{name}_{digest}_int8_ort{ort.__version__}.onnx"

        def make_int8(path: Path) -> None:
            if not is_intact(float_path):
                make_float(float_path)
            quantize_int8(float_path, path)

        self.session = cached_session(self.path, make_int8, threads)

    def __call__(self, *inputs: np.ndarray) -> list[np.ndarray]:
        """Run the graph on float32 inputs given in ``input_names`` order."""
        if len(inputs) != len(self.input_names):
            raise ValueError(
                f"inputs: expected {len(self.input_names)} arrays ({', '.join(self.input_names)}), got {len(inputs)}"
            )
        feed = {n: np.ascontiguousarray(x, dtype=np.float32) for n, x in zip(self.input_names, inputs, strict=True)}
        return self.session.run(None, feed, _shrink_arena())

    def threads(self) -> dict[str, Any]:
        """The session's effective thread settings (read back from onnxruntime)."""
        return session_threads(self.session)


def _shrink_arena() -> Any:
    """Run options that give the CPU arena's growth back after a run (else a run's peak stays resident for good)."""
    import onnxruntime as ort

    options = ort.RunOptions()
    options.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
    return options


def as_numpy(t: torch.Tensor | np.ndarray) -> np.ndarray:
    """A float32 C-contiguous numpy view (or copy when needed) of a CPU tensor or array."""
    if isinstance(t, torch.Tensor):
        t = t.detach().float().cpu().numpy()
    return np.ascontiguousarray(t, dtype=np.float32)
