"""o2vmap: online open-vocabulary 3D mapping on a sparse voxel map.

The Rust core lives in :mod:`o2vmap._core` (built by maturin). Python modules keep the torch field, perception models,
the mapping loop, datasets, evaluation and the CLI. Heavy submodules are imported lazily so that ``import o2vmap``
stays cheap.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
