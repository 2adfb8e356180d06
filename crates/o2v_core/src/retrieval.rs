//! The retrieval map of object instances, merged by feature similarity over centroid distance. (Being written.)

use crate::config::RetrievalConfig;

/// Object instances observed so far.
#[derive(Clone, Debug)]
pub struct RetrievalMap {
    /// Merge settings.
    pub config: RetrievalConfig,
}

impl RetrievalMap {
    /// An empty retrieval map for features of dimension `dim`.
    pub fn new(config: RetrievalConfig, _dim: usize) -> Self {
        RetrievalMap { config }
    }
}
