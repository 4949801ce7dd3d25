//! The IMU driver's MAVLink serial line (`omav_kit::line`) against a flight controller played
//! on a pseudo-terminal: frames cut at random by the line and mixed with noise are all found,
//! every noise byte is counted, a hang-up (the flight controller gone) is a lost line, not a
//! failure, and when a flight controller is there again at the same path the line comes back
//! on its own and the frames flow again. The service loop is the real one (a WaitSet woken by
//! the tty), with a watchdog.

use omav_kit::line::{run_on_line, MavLine};
use omav_kit::wire::{MavEndpoint, Peer, COMP_IMU_DRIVER};
use omav_runtime::{LineAccess, LoopEnd, Ports, SerialLink};
use omav_wire::mavlink as mav;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Frames the flight controller sends before and after its restart.
const BEFORE: u64 = 300;
const AFTER: u64 = 200;
/// The whole test's bound.
const WATCHDOG: Duration = Duration::from_secs(30);

/// A deterministic byte source (xorshift).
struct Noise(u32);
impl Noise {
    fn byte(&mut self) -> u8 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 17;
        self.0 ^= self.0 << 5;
        (self.0 >> 8) as u8
    }
}

/// Plays the flight controller on `master`: `n` HIGHRES_IMU frames, written in pieces of 1
/// to 40 bytes, with noise between some of them (random bytes, a false start byte with a
/// plausible HEARTBEAT header, MAVLink 1's start byte, a frame cut short). Returns the noise
/// bytes it wrote.
fn play(master: &SerialLink, fc: &mut mav::Sender, n: u64, rng: &mut Noise) -> u64 {
    let mut frame = [0u8; mav::MAX_FRAME];
    let mut noise_bytes = 0u64;
    let mut out = Vec::new();
    for k in 0..n {
        out.clear();
        if k % 3 == 1 {
            let len = 1 + rng.byte() as usize % 24;
            for _ in 0..len {
                // No start byte in the random part: what each false start does is fixed below.
                out.push(rng.byte() & 0x7F);
            }
            match k % 4 {
                0 => out.extend_from_slice(&[mav::STX_V2, 9, 0, 0, 0, 0, 0, 0, 0, 0, 0x42]),
                1 => out.extend_from_slice(&[0xFE, 9, 0, 1, 1, 0]),
                2 => {
                    // A frame cut short: its start byte and header, half its payload.
                    let m = fc.frame(&mav::heartbeat(0, true), &mut frame, None);
                    out.extend_from_slice(&frame[..m / 2]);
                }
                _ => {}
            }
            noise_bytes += out.len() as u64;
        }
        let imu = omav_messages::HwImu { accel_i_mps2: [0.1, 0.2, 9.81], gyro_i_radps: [0.01, 0.0, 0.0], ..Default::default() };
        let m = fc.frame(&mav::imu_to_mavlink(&imu), &mut frame, None);
        out.extend_from_slice(&frame[..m]);
        let mut at = 0;
        while at < out.len() {
            let piece = (1 + rng.byte() as usize % 40).min(out.len() - at);
            let mut done = 0;
            while done < piece {
                done += master.write(&out[at + done..at + piece]).expect("the master writes");
            }
            at += piece;
            // Every tenth frame pauses after its first piece, so the reader sees that piece
            // alone however late it is scheduled (a starved reader otherwise took whole
            // frames: CI saw 0 split frames once).
            if k % 10 == 5 && at < out.len() && at == piece {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    noise_bytes
}

#[test]
fn a_line_cut_at_random_and_noisy_delivers_every_frame_and_comes_back_after_a_hang_up() {
    let dir = std::env::temp_dir().join(format!("omav-serial-line-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let at = dir.join("fc.tty");
    let (master, slave) = SerialLink::pty().unwrap();
    std::os::unix::fs::symlink(&slave, &at).unwrap();

    let ns = format!("serialline{}", std::process::id());
    let p = Ports::new("omav-serial-line", &ns).expect("ports");
    let wake = p.wake_listener("serial-line").expect("wake listener");
    let hangups = Arc::new(AtomicU64::new(0));
    let noise_total = Arc::new(AtomicU64::new(0));
    let fc_thread = {
        let (hangups, noise_total, at) = (hangups.clone(), noise_total.clone(), at.clone());
        std::thread::spawn(move || {
            let mut rng = Noise(0x9E37_79B9);
            let mut fc = mav::Sender::new(1, 1);
            // The driver opens the line: give it time (the frames before are flushed).
            std::thread::sleep(Duration::from_millis(300));
            let mut noise = play(&master, &mut fc, BEFORE, &mut rng);
            // Everything written has been read before the flight controller goes away.
            std::thread::sleep(Duration::from_millis(300));
            drop(master);
            let t0 = Instant::now();
            while hangups.load(Ordering::SeqCst) == 0 {
                assert!(t0.elapsed() < WATCHDOG, "the driver never saw the hang-up");
                std::thread::sleep(Duration::from_millis(5));
            }
            // The flight controller is back (a new pseudo-terminal, the same path).
            let (master, slave) = SerialLink::pty().unwrap();
            let tmp = at.with_extension("new");
            std::os::unix::fs::symlink(&slave, &tmp).unwrap();
            std::fs::rename(&tmp, &at).unwrap();
            // The driver retries every 0.5 s: its open flushes what came before.
            std::thread::sleep(Duration::from_millis(1200));
            noise += play(&master, &mut fc, AFTER, &mut rng);
            noise_total.store(noise, Ordering::SeqCst);
            std::thread::sleep(Duration::from_millis(500));
            drop(master);
        })
    };

    let mut line = MavLine::new(at.clone(), 921_600, LineAccess::Read);
    let mut ep = MavEndpoint::new(COMP_IMU_DRIVER, None);
    let peer = Peer::flight_controller("0.0.0.0:0".parse().unwrap());
    let (mut imu, mut other) = (0u64, 0u64);
    let t0 = Instant::now();
    let end = run_on_line(&wake, &mut line, Duration::from_millis(10), |l, line| {
        if let Some(l) = l {
            while let Some((_, m)) = line.recv(l, &mut ep, &peer)? {
                match m {
                    mav::MavMessage::HIGHRES_IMU(_) => imu += 1,
                    _ => other += 1,
                }
            }
        }
        hangups.store(line.counters.hangups, Ordering::SeqCst);
        assert!(t0.elapsed() < WATCHDOG, "watchdog: {imu} frames, {:?}", line.counters);
        // Until the second flight controller has gone too.
        Ok(line.counters.hangups < 2)
    })
    .expect("the loop ran");
    fc_thread.join().unwrap();
    let c = line.counters;
    eprintln!("{imu} IMU frames, {other} others, line {c:?}, link {:?}", ep.stats);
    assert_eq!(end, LoopEnd::Done);
    assert_eq!(imu, BEFORE + AFTER, "every frame, before and after the hang-up");
    assert_eq!(other, 0, "the cut-short heartbeats are never taken");
    assert_eq!((c.opens, c.hangups), (2, 2), "opened, lost, opened again on its own, lost at the end");
    assert_eq!(c.skipped_bytes, noise_total.load(Ordering::SeqCst), "every noise byte is counted, nothing else");
    assert!(c.split_frames > 0, "frames were cut by the reads");
    assert!(ep.stats.crc_errors > 0, "the false starts and torn frames failed their checksums");
    assert_eq!(ep.stats.frames, BEFORE + AFTER);
    std::fs::remove_dir_all(&dir).ok();
}
