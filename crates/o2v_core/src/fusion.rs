//! Frame integration: back-projection, allocation, adaptive splitting and multi-view voting. (Being written.)
