//! A recorded run's safety timeline, for looking into a fault: every change of the bridge's
//! safety state, the flight controller's mode and the controller's, with the true pose at
//! that moment, and the true pose every `--every` seconds in a window.
//!
//! `cargo run --release -p omav --example timeline -- RUN.mcap [FROM_S TO_S EVERY_S]`

use omav_messages::{topics, ActuatorsCommand, ControlWrench, HwActuators, RosType, SimTruth};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(a.len() >= 2, "usage: timeline RUN.mcap [FROM_S TO_S EVERY_S]");
    let bytes = std::fs::read(&a[1])?;
    let num = |i: usize, d: f64| a.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (from, to, every) = (num(2, 0.0), num(3, 1e9), num(4, 0.5));
    let mut last_truth: Option<SimTruth> = None;
    let (mut cw_s, mut cmd_s, mut fc) = (255u8, 255u8, 255u8);
    let mut next_print = from;
    for m in mcap::MessageStream::new(&bytes)? {
        let Ok(m) = m else { break };
        let topic = m.channel.topic.trim_start_matches('/');
        let pose = |t: &Option<SimTruth>| {
            t.map(|t| {
                format!(
                    "p [{:+.3} {:+.3} {:+.3}] q [{:+.3} {:+.3} {:+.3} {:+.3}] coll {}",
                    t.position_w_m[0], t.position_w_m[1], t.position_w_m[2], t.q_wb[0], t.q_wb[1], t.q_wb[2], t.q_wb[3], t.collisions
                )
            })
            .unwrap_or_default()
        };
        if topic == topics::SIM_TRUTH.name {
            let t = SimTruth::decode_cdr(&m.data)?;
            let s = t.header.stamp_ns as f64 * 1e-9;
            last_truth = Some(t);
            if s >= next_print && s <= to {
                next_print = s + every;
                println!("{s:8.3}  truth {}", pose(&last_truth));
            }
        } else if topic == topics::CONTROL_WRENCH.name {
            let c = ControlWrench::decode_cdr(&m.data)?;
            if c.safety != cw_s {
                cw_s = c.safety;
                println!(
                    "{:8.3}  control/wrench safety {} lost {:#x} armed {} f [{:+.1} {:+.1} {:+.1}]  {}",
                    c.header.stamp_ns as f64 * 1e-9,
                    c.safety,
                    c.lost,
                    c.armed,
                    c.force_b_n[0],
                    c.force_b_n[1],
                    c.force_b_n[2],
                    pose(&last_truth)
                );
            }
        } else if topic == topics::ACTUATORS_COMMAND.name {
            let c = ActuatorsCommand::decode_cdr(&m.data)?;
            if c.safety != cmd_s {
                cmd_s = c.safety;
                println!("{:8.3}  actuators/command safety {} lost {:#x}  {}", c.header.stamp_ns as f64 * 1e-9, c.safety, c.lost, pose(&last_truth));
            }
        } else if topic == topics::HW_ACTUATORS.name {
            let h = HwActuators::decode_cdr(&m.data)?;
            if h.fc_mode != fc {
                fc = h.fc_mode;
                println!("{:8.3}  hw/actuators fc_mode {} armed {} offset {:?}  {}", h.header.stamp_ns as f64 * 1e-9, h.fc_mode, h.armed, h.hold_offset_w_m, pose(&last_truth));
            }
        }
    }
    Ok(())
}
