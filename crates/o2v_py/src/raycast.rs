//! (being written) `VoxelMap` methods for raycast.
