"""The class lists of the public 3D protocols (package data), and a protocol built from any class list.

A :class:`Protocol3D` names the classes a map is scored on (their index is the class index everywhere: ground
truth, predictions, confusion matrix, ``PRED.txt``), the dataset's own ids of those classes (``raw_ids``: a ground
truth vertex whose id is not one of them is ignored), the class indices that are prompts only or background, and
the head / common / tail splits where the protocol defines them.

The built-in protocols ship as JSON under ``o2vmap/eval/data/`` (see ``SOURCES.md`` there for where every list
comes from and its licence):

- ``replica``: 51 classes, OVO's ``Replica/eval_info.yaml`` (Replica class ids of ``info_semantic.json``); head,
  common and tail are the first, second and third 17 classes of that list (most popular first).
- ``scannet20``: the 20 ScanNet benchmark classes by NYU40 id, plus OVO's prompt-only class ``background``.
- ``scannet200``: ScanNet200's 200 classes by ScanNet category id (``scannetv2-labels.combined.tsv``'s ``id``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from importlib import resources

import numpy as np

BUILTIN_PROTOCOLS: tuple[str, ...] = ("replica", "scannet20", "scannet200")
"""Names of the protocols shipped as package data."""


@dataclass(frozen=True)
class Protocol3D:
    """The classes of one 3D semantic protocol."""

    name: str
    """Protocol name (``replica``, ``scannet20``, ``scannet200`` or ``custom``)."""
    class_names: tuple[str, ...]
    """Class ``i``'s name; also the prompt text of class ``i`` (through the prompt template)."""
    raw_ids: tuple[int | None, ...] = ()
    """The dataset's id of class ``i`` (None: a prompt-only class no ground truth carries); empty for ``custom``."""
    background: tuple[int, ...] = ()
    """Class indices of walls, floors, ceilings (dropped with ``ignore_background``)."""
    splits: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    """Named class subsets scored on their own (Replica: ``head``, ``common``, ``tail``)."""
    source: str = ""
    """Where the lists come from (and their licence)."""
    extra: Mapping[str, object] = field(default_factory=dict)
    """Everything else the data file records (raw class names, popularity, scene list, notes)."""

    def __post_init__(self) -> None:
        """Check the lists (ValueError naming the field)."""
        if not self.class_names:
            raise ValueError(f"protocol {self.name!r}: class_names is empty")
        if any(not isinstance(n, str) or not n.strip() for n in self.class_names):
            raise ValueError(f"protocol {self.name!r}: class_names must be non-empty strings")
        if len(set(self.class_names)) != len(self.class_names):
            dupes = sorted({n for n in self.class_names if self.class_names.count(n) > 1})
            raise ValueError(f"protocol {self.name!r}: class_names repeats {dupes}")
        if self.raw_ids and len(self.raw_ids) != len(self.class_names):
            raise ValueError(
                f"protocol {self.name!r}: raw_ids has {len(self.raw_ids)} entries for {len(self.class_names)} classes"
            )
        known = [r for r in self.raw_ids if r is not None]
        if len(set(known)) != len(known):
            raise ValueError(f"protocol {self.name!r}: raw_ids repeats an id")
        num = len(self.class_names)
        for what, indices in [("background", self.background), *self.splits.items()]:
            if any(not 0 <= int(i) < num for i in indices):
                raise ValueError(f"protocol {self.name!r}: {what} holds a class index outside [0, {num})")

    @property
    def num_classes(self) -> int:
        """Number of classes C."""
        return len(self.class_names)

    def classes_of_raw(self, raw: np.ndarray) -> np.ndarray:
        """The class index of each dataset id, -1 for ids that are not one of the protocol's.

        Args:
            raw: Integer array of dataset ids (any shape).

        Returns:
            int64 array of the same shape.

        Raises:
            ValueError: The protocol has no dataset ids (``custom``).
        """
        if not self.raw_ids:
            raise ValueError(f"protocol {self.name!r} has no dataset ids; its labels are class indices already")
        raw = np.asarray(raw, dtype=np.int64)
        ids = np.array([-1 if r is None else r for r in self.raw_ids], dtype=np.int64)
        classes = np.arange(ids.size, dtype=np.int64)
        keep = ids >= 0
        ids, classes = ids[keep], classes[keep]
        order = np.argsort(ids)
        ids, classes = ids[order], classes[order]
        pos = np.clip(np.searchsorted(ids, raw), 0, ids.size - 1)
        return np.where(ids[pos] == raw, classes[pos], -1)

    def to_json(self) -> dict[str, object]:
        """The protocol's lists, JSON-able (recorded in reports)."""
        return {
            "name": self.name,
            "classes": list(self.class_names),
            "background": list(self.background),
            "splits": {k: list(v) for k, v in self.splits.items()},
            "source": self.source,
        }


@cache
def load_protocol(name: str) -> Protocol3D:
    """One of the built-in protocols (:data:`BUILTIN_PROTOCOLS`), read from the package data.

    Raises:
        ValueError: Unknown name (lists the known ones).
    """
    if name not in BUILTIN_PROTOCOLS:
        raise ValueError(f"protocol: expected one of {', '.join(BUILTIN_PROTOCOLS)}, got {name!r}")
    text = resources.files("o2vmap.eval").joinpath("data", f"{name}.json").read_text(encoding="utf-8")
    data = json.loads(text)
    core = {"name", "class_names", "raw_ids", "background", "splits", "source"}
    return Protocol3D(
        name=str(data["name"]),
        class_names=tuple(str(n) for n in data["class_names"]),
        raw_ids=tuple(None if r is None else int(r) for r in data["raw_ids"]),
        background=tuple(int(i) for i in data.get("background", [])),
        splits={str(k): tuple(int(i) for i in v) for k, v in data.get("splits", {}).items()},
        source=str(data.get("source", "")),
        extra={k: v for k, v in data.items() if k not in core},
    )


def custom_protocol(class_names: Sequence[str], source: str = "") -> Protocol3D:
    """A protocol over a given class list (labels are indices into it; no dataset ids, no splits).

    Args:
        class_names: Class ``i``'s name, unique and non-empty.
        source: Where the list came from (e.g. the classes file).
    """
    return Protocol3D(name="custom", class_names=tuple(str(n).strip() for n in class_names), source=source)
