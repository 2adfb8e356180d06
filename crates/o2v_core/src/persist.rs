//! Versioned, checksummed binary save/load of the whole map with atomic writes. (Being written.)
