//! `rosgraph_msgs`: the simulated clock on `/clock`.

use super::builtin_interfaces::Time;
use crate::ros_message;

ros_message! {
    /// Published on `/clock` by a bag player (`--clock`); nodes with `use_sim_time` follow it.
    "rosgraph_msgs"::Clock;
    deps [Time];
    text "builtin_interfaces/Time clock\n";
    { clock: Time }
}
