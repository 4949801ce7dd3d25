//! Any datagram into every NatNet decoder: an error or a value, never a panic; a frame that
//! decodes re-encodes to one that decodes the same.
#![no_main]
use libfuzzer_sys::fuzz_target;
use omav_wire::natnet;

fuzz_target!(|data: &[u8]| {
    let _ = natnet::decode_serverinfo(data);
    let _ = natnet::decode_modeldef(data);
    let mut s = natnet::StreamStats::default();
    let _ = s.receive(data, 1);
    if let Ok(f) = natnet::decode_frame(data) {
        let mut out = Vec::new();
        natnet::encode_frame(&mut out, f.frame_number, &f.bodies[..f.n_bodies], f.timestamp_s, f.transmit_ticks);
        let g = natnet::decode_frame(&out).expect("a re-encoded frame decodes");
        assert_eq!(g.frame_number, f.frame_number);
        assert_eq!(g.n_bodies, f.n_bodies);
        // Bit for bit (decode refuses NaN, so the values compare).
        assert_eq!(&g.bodies[..g.n_bodies], &f.bodies[..f.n_bodies]);
    }
});
