//! Quality-of-service profiles, named as ROS 2 names them.

/// Delivery guarantee.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reliability {
    /// Newest data wins; a slow subscriber loses old samples, a publisher never waits.
    BestEffort,
    /// Every sample is delivered while the subscriber keeps up with `depth`; the publisher
    /// waits (iceoryx2, in-process) or retransmits (DDS) rather than drop.
    Reliable,
}

/// Whether late-joining subscribers get samples published before they joined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Durability {
    Volatile,
    /// The last `depth` samples are kept and handed to late joiners (ROS "latched").
    TransientLocal,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Qos {
    pub reliability: Reliability,
    pub durability: Durability,
    /// Keep-last history depth.
    pub depth: usize,
}

impl Qos {
    /// `rmw_qos_profile_sensor_data`: best effort, volatile, depth 5.
    pub const fn sensor_data() -> Self {
        Self { reliability: Reliability::BestEffort, durability: Durability::Volatile, depth: 5 }
    }

    /// The ROS 2 default: reliable, volatile, keep last `depth`.
    pub const fn reliable(depth: usize) -> Self {
        Self { reliability: Reliability::Reliable, durability: Durability::Volatile, depth }
    }

    /// Reliable + transient local, for maps, meshes and static transforms.
    pub const fn transient_local(depth: usize) -> Self {
        Self { reliability: Reliability::Reliable, durability: Durability::TransientLocal, depth }
    }

    pub fn is_reliable(&self) -> bool {
        self.reliability == Reliability::Reliable
    }
}

impl Default for Qos {
    fn default() -> Self {
        Self::reliable(10)
    }
}
