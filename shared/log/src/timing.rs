//! The timing of a log's topics: each of our channels' messages carry their header's
//! `publish_ns` as their MCAP log time ([`crate::McapLog::log`]), so a log says, after the
//! flight, how regularly each topic was published: its period (the median gap), the gaps
//! later than the period by more than a bound, the longest gap. This is how a late service
//! is found whose lateness stayed within its deadline (a deadline miss is counted live by
//! the supervisor; this sees everything below it too).

use crate::readable_prefix;
use mcap::McapError;
use std::collections::BTreeMap;

/// One topic's publication timing.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicTiming {
    /// The channel's topic (with its leading `/`).
    pub topic: String,
    pub samples: u64,
    /// The median gap between two consecutive samples (ns): the topic's period.
    pub period_ns: u64,
    /// Gaps longer than the period by more than the bound asked for.
    pub late: u64,
    /// The 99th percentile and the longest gap (ns).
    pub p99_gap_ns: u64,
    pub max_gap_ns: u64,
}

/// Every one of our topics (schemas `omav_msgs/…`; the scene's derived channels aside) with
/// at least two samples, by name: gaps over `period + late_ns` are counted late. Reads the
/// file's readable prefix only (a killed writer's log is timed up to its torn end).
pub fn topic_timing(bytes: &[u8], late_ns: u64) -> Result<Vec<TopicTiming>, McapError> {
    let (n, _) = readable_prefix(bytes);
    let mut times: BTreeMap<u16, (String, Vec<u64>)> = BTreeMap::new();
    for m in mcap::MessageStream::new_with_options(&bytes[..n], mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs)? {
        let m = m?;
        if m.channel.schema.as_ref().is_some_and(|s| s.name.starts_with("omav_msgs/")) {
            times.entry(m.channel.id).or_insert_with(|| (m.channel.topic.clone(), Vec::new())).1.push(m.log_time);
        }
    }
    let mut out = Vec::with_capacity(times.len());
    for (topic, mut t) in times.into_values() {
        if t.len() < 2 {
            continue;
        }
        t.sort_unstable();
        let mut gaps: Vec<u64> = t.windows(2).map(|w| w[1] - w[0]).collect();
        gaps.sort_unstable();
        let period_ns = gaps[gaps.len() / 2];
        let late = gaps.iter().filter(|&&g| g > period_ns + late_ns).count() as u64;
        let p99_gap_ns = gaps[((gaps.len() - 1) as f64 * 0.99).round() as usize];
        out.push(TopicTiming { topic, samples: t.len() as u64, period_ns, late, p99_gap_ns, max_gap_ns: *gaps.last().expect("two samples") });
    }
    out.sort_by(|a, b| a.topic.cmp(&b.topic));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use omav_messages::{topics, SensorsFt, SensorsImu};
    use std::io::Cursor;

    /// A 1 kHz topic with three gaps 2.5 ms late and a 500 Hz one on time: the period is each
    /// one's own, the late gaps are counted against it, the longest is the longest.
    #[test]
    fn late_gaps_are_counted_against_each_topics_own_period() {
        let mut cur = Cursor::new(Vec::new());
        {
            let mut log = crate::McapLog::new(&mut cur).unwrap();
            let mut t = 1_000_000_000u64;
            for k in 0..1000u64 {
                t += if k % 300 == 299 { 3_500_000 } else { 1_000_000 };
                let mut ft = SensorsFt::default();
                ft.header.publish_ns = t;
                log.log(&topics::SENSORS_FT, &ft).unwrap();
                if k % 2 == 0 {
                    let mut imu = SensorsImu::default();
                    imu.header.publish_ns = 1_000_000_000 + k * 1_000_000;
                    log.log(&topics::SENSORS_IMU, &imu).unwrap();
                }
            }
            log.finish().unwrap();
        }
        let t = topic_timing(&cur.into_inner(), 1_500_000).unwrap();
        assert_eq!(t.len(), 2, "{t:?}");
        let ft = t.iter().find(|x| x.topic == "/sensors/ft").unwrap();
        assert_eq!((ft.samples, ft.period_ns, ft.late, ft.max_gap_ns), (1000, 1_000_000, 3, 3_500_000));
        let imu = t.iter().find(|x| x.topic == "/sensors/imu").unwrap();
        assert_eq!((imu.samples, imu.period_ns, imu.late, imu.max_gap_ns), (500, 2_000_000, 0, 2_000_000));
    }
}
