//! Ray traversal of the sparse base grid (3D-DDA) and sampling helpers. (Being written.)
