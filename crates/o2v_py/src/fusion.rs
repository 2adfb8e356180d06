//! (being written) `VoxelMap` methods for fusion.
