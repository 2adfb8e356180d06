//! Per-voxel text relevance: dot products and LERF relevancy against canonical negatives. (Being written.)
