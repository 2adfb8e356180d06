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

impl RetrievalMap {
    /// Write the instances section (placeholder until the retrieval map lands).
    pub fn encode(&self, e: &mut crate::persist::Encoder) {
        e.tag(b"INST");
    }
    /// Read the instances section (placeholder until the retrieval map lands).
    pub fn decode(d: &mut crate::persist::Decoder, config: &crate::MapConfig) -> crate::Result<Self> {
        d.tag(b"INST")?;
        Ok(RetrievalMap::new(config.retrieval.clone(), config.feature_dim))
    }
}
