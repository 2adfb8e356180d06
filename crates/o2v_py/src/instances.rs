//! (being written) `VoxelMap` methods for instances.
