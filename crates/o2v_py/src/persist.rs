//! (being written) `VoxelMap` methods for persist.
