//! `builtin_interfaces`: time stamps and durations.

use crate::ros_message;

ros_message! {
    /// A point in time: seconds and nanoseconds since the epoch of the clock in use.
    "builtin_interfaces"::Time;
    deps [];
    text "int32 sec\nuint32 nanosec\n";
    { sec: i32, nanosec: u32 }
}

ros_message! {
    /// A signed span of time.
    "builtin_interfaces"::Duration;
    deps [];
    text "int32 sec\nuint32 nanosec\n";
    { sec: i32, nanosec: u32 }
}

impl Time {
    /// From nanoseconds since the epoch (negative times floor to the earlier second).
    pub fn from_nanos(ns: i64) -> Self {
        Self { sec: ns.div_euclid(1_000_000_000) as i32, nanosec: ns.rem_euclid(1_000_000_000) as u32 }
    }

    pub fn as_nanos(&self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

impl Duration {
    pub fn from_nanos(ns: i64) -> Self {
        Self { sec: ns.div_euclid(1_000_000_000) as i32, nanosec: ns.rem_euclid(1_000_000_000) as u32 }
    }

    pub fn as_nanos(&self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}
