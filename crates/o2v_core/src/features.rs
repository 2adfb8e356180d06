//! Per-leaf, per-scale language feature queues in a contiguous arena. (Being written.)

use crate::config::MapConfig;

/// Feature queues of all (node, scale) pairs.
#[derive(Clone, Debug)]
pub struct FeatureQueues {
    /// Feature dimension D.
    pub dim: usize,
}

impl FeatureQueues {
    /// Empty queues for the given map settings.
    pub fn new(config: &MapConfig) -> Self {
        FeatureQueues {
            dim: config.feature_dim,
        }
    }
}

impl FeatureQueues {
    /// Copy the queues of `parent` into each of `children` (placeholder until the queues land).
    pub fn inherit(&mut self, _parent: u32, _children: &[u32; 8]) {}
}

impl FeatureQueues {
    /// Write the queues section (placeholder until the queues land).
    pub fn encode(&self, e: &mut crate::persist::Encoder) {
        e.tag(b"QUEU");
    }
    /// Read the queues section (placeholder until the queues land).
    pub fn decode(d: &mut crate::persist::Decoder, config: &MapConfig, _num_nodes: usize) -> crate::Result<Self> {
        d.tag(b"QUEU")?;
        Ok(FeatureQueues::new(config))
    }
}
