"""Neural implicit geometry and color field on the sparse voxel map (torch)."""
