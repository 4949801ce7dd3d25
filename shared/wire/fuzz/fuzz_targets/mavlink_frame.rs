//! Any datagram into the MAVLink 2 decoder and the link counters: an error or a frame, never
//! a panic; a frame that decodes re-encodes to a frame that decodes the same. Random bytes
//! rarely carry a valid checksum, so each input is also framed with a valid one (its first
//! byte picks the message id): the payload decoders get fuzzed too.
#![no_main]
use libfuzzer_sys::fuzz_target;
use omav_wire::mavlink;

fn check(stats: &mut mavlink::LinkStats, frame: &[u8]) {
    if let Ok((h, m)) = stats.receive(frame, None) {
        let mut out = [0u8; mavlink::MAX_FRAME];
        let n = mavlink::encode(h, &m, &mut out, None);
        let (h2, m2) = mavlink::decode(&out[..n], None).expect("a re-encoded frame decodes");
        assert_eq!(h, h2);
        // Compared as bytes: a NaN payload field is not equal to itself.
        let mut again = [0u8; mavlink::MAX_FRAME];
        let n2 = mavlink::encode(h2, &m2, &mut again, None);
        assert_eq!(&out[..n], &again[..n2]);
        let _ = mavlink::imu_from_mavlink(&m, 0);
        let _ = mavlink::actuators_from_mavlink(&m);
        let _ = mavlink::fc_mode_of(&m);
        let _ = mavlink::fc_command_mode(&m);
    }
}

fuzz_target!(|data: &[u8]| {
    let mut stats = mavlink::LinkStats::default();
    check(&mut stats, data);
    assert_eq!(stats.frames + stats.errors(), 1);
    if let Some((&pick, payload)) = data.split_first() {
        let id: u32 = [0, 105, 59100, 59101][pick as usize % 4];
        let payload = &payload[..payload.len().min(255)];
        let mut f = vec![0xFD, payload.len() as u8, 0, 0, pick, 1, 1];
        f.extend_from_slice(&id.to_le_bytes()[..3]);
        f.extend_from_slice(payload);
        let crc = mavlink::frame_crc(&f[1..], id);
        f.extend_from_slice(&crc.to_le_bytes());
        check(&mut stats, &f);
    }
});
