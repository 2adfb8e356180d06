//! (being written) `VoxelMap` methods for relevance.
