//! Stamps as seconds: conversions between `builtin_interfaces/Time` and
//! `f64` seconds, the one place the nodes, the bag tools and the trainer take
//! them from (no DDS needed for arithmetic on stamps).

use crate::builtin_interfaces::Time;
use crate::std_msgs::Header;

/// Seconds of a `builtin_interfaces/Time`.
pub fn time_secs(t: &Time) -> f64 {
    f64::from(t.sec) + f64::from(t.nanosec) * 1e-9
}

/// Seconds of a header's stamp.
pub fn header_secs(h: &Header) -> f64 {
    time_secs(&h.stamp)
}

/// A `builtin_interfaces/Time` from seconds (non-negative, finite: NaN and
/// negative times become 0, times past `i32::MAX` seconds saturate).
pub fn time_from_secs(secs: f64) -> Time {
    let secs = if secs.is_finite() { secs.max(0.0) } else { 0.0 };
    let whole = secs.floor();
    let mut nanosec = ((secs - whole) * 1e9).round() as u32;
    let mut sec = whole as i64;
    if nanosec >= 1_000_000_000 {
        nanosec -= 1_000_000_000;
        sec += 1;
    }
    Time {
        sec: sec.min(i64::from(i32::MAX)) as i32,
        nanosec,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seconds_round_trip_to_the_nanosecond() {
        for s in [0.0, 1.5, 33.366_666_667, 1_797_623_360.25] {
            let t = time_from_secs(s);
            assert!((time_secs(&t) - s).abs() < 1e-6, "{s} -> {t:?}");
        }
    }

    #[test]
    fn a_fraction_that_rounds_up_carries_into_the_seconds() {
        let t = time_from_secs(1.999_999_999_9);
        assert_eq!((t.sec, t.nanosec), (2, 0));
    }

    #[test]
    fn bad_times_become_zero_or_saturate() {
        for s in [f64::NAN, -3.0, f64::NEG_INFINITY, f64::INFINITY] {
            assert_eq!(time_from_secs(s), Time { sec: 0, nanosec: 0 }, "{s}");
        }
        assert_eq!(time_from_secs(1e12).sec, i32::MAX);
    }
}
