//! A frame's or a message's time, as ROS stamps it.

use serde::{Deserialize, Serialize};

/// A message's header stamp.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Stamp {
    pub sec: i32,
    pub nanosec: u32,
}

impl Stamp {
    /// A time in seconds, to the nanosecond.
    pub fn from_seconds(seconds: f64) -> Stamp {
        let sec = seconds.floor();
        Stamp {
            sec: sec as i32,
            nanosec: ((seconds - sec) * 1e9).round().min(999_999_999.0) as u32,
        }
    }

    pub fn seconds(self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }

    pub fn nanoseconds(self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
}
