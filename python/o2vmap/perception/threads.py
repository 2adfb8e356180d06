"""Thread settings of the perception models, so perception and the field share the cores without oversubscription.

Three pools can run perception and mapping work in one process:

- torch's intra-op pool: **one per process** (``torch.set_num_threads`` is global, every Python thread uses it),
  shared by the field's training steps and any perception model run in torch;
- onnxruntime's pools: **one per session**, sized by the session options (``threads`` of the perception
  configs); with one intra-op thread the calling thread does all the work and no pool thread exists;
- the core's rayon pool (``o2vmap._core.set_num_threads``), set by the mapper;
- OpenCV's pool (``cv2.setNumThreads``, one thread per core by default), process-wide: perception's OpenCV
  calls (mask crops, resizes) are small, but it is reported so a run summary shows it.

onnxruntime's pool threads spin (busy-wait) between operators by default, which burns a core the field could
use; sessions made here turn spinning off. The recommended split on 2 cores (the ``cpu`` preset) is one torch
thread and one core thread for the mapping loop (``num_threads=1``) and one onnxruntime thread per perception
session (``threads=1``): perception runs in its own worker thread, so the two loops use one core each.
"""

from __future__ import annotations

from typing import Any

SPIN_KEYS = ("session.intra_op.allow_spinning", "session.inter_op.allow_spinning")
"""onnxruntime session config entries that control busy-waiting of pool threads."""


def resolve_threads(threads: int | None, name: str = "threads") -> int:
    """The intra-op thread count a session should use.

    Args:
        threads: A count >= 1, or None for torch's current intra-op thread count (the mapper sets it from its
            ``num_threads`` before building the perception models).
        name: Argument name for error messages.

    Raises:
        TypeError: If ``threads`` is not an int or None.
        ValueError: If it is < 1.
    """
    if threads is None:
        import torch  # here, not at import: the onnxruntime helpers below must not cost a torch import

        return max(1, torch.get_num_threads())
    if isinstance(threads, bool) or not isinstance(threads, int):
        raise TypeError(f"{name} must be an int >= 1 or None, got {type(threads).__name__}")
    if threads < 1:
        raise ValueError(f"{name} must be >= 1 or None, got {threads}")
    return threads


def session_options(threads: int) -> Any:
    """Session options for onnxruntime: ``threads`` intra-op threads, one inter-op thread (sequential), no spinning."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    for key in SPIN_KEYS:
        options.add_session_config_entry(key, "0")
    return options


def session_threads(session: Any) -> dict[str, Any]:
    """Effective thread settings of an onnxruntime session, read back from its options."""
    options = session.get_session_options()
    spinning = options.get_session_config_entry(SPIN_KEYS[0]) if options else ""
    return {
        "intra_op": int(options.intra_op_num_threads),
        "inter_op": int(options.inter_op_num_threads),
        "spinning": spinning != "0",
    }


def torch_threads() -> dict[str, int]:
    """The process-wide torch pools: intra-op threads (shared with the field) and inter-op threads."""
    import torch

    return {"intra_op": int(torch.get_num_threads()), "inter_op": int(torch.get_num_interop_threads())}


def perception_threads(segmenter: Any, embedder: Any) -> dict[str, Any]:
    """The effective thread settings of a segmenter and an embedder, for a run summary.

    Args:
        segmenter: A :class:`~o2vmap.perception.segmenter.Segmenter`.
        embedder: An :class:`~o2vmap.perception.embedder.Embedder`.

    Returns:
        ``{"torch": {...}, "opencv": n, "segmenter": segmenter.threads(), "embedder": embedder.threads()}``
        (backends without a ``threads`` method report ``{}``).
    """

    def of(model: Any) -> dict[str, Any]:
        report = getattr(model, "threads", None)
        return dict(report()) if callable(report) else {}

    import cv2

    return {
        "torch": torch_threads(),
        "opencv": int(cv2.getNumThreads()),
        "segmenter": of(segmenter),
        "embedder": of(embedder),
    }
