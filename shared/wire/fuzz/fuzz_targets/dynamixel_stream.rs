//! Any byte stream, cut into reads anywhere, into the Dynamixel deframer, and every packet it
//! finds into a chain of emulated servos (the rig's side of the arm's bus): never a panic,
//! never more waiting than one longest packet, the chain's answers are packets the deframer
//! takes back whole, and a valid broadcast ping after the noise is still found and answered
//! by every servo. The first
//! byte of the input picks the read sizes.
#![no_main]
use libfuzzer_sys::fuzz_target;
use omav_wire::dynamixel::{self as dxl, Chain, Deframer};

fuzz_target!(|data: &[u8]| {
    let Some((&cut, bytes)) = data.split_first() else { return };
    let cut = 1 + cut as usize;
    let mut d = Deframer::new();
    let mut chain = Chain::new(&[1, 2, 3]);
    let mut answers = Vec::new();
    for chunk in bytes.chunks(cut) {
        assert_eq!(d.push(chunk), chunk.len(), "there is always room for a read");
        while let Some(p) = d.next() {
            chain.handle(&p, &mut answers);
        }
        assert!(d.pending() <= dxl::MAX_PACKET);
    }
    // What the servos answered is whole packets, each taken back.
    let mut back = Deframer::new();
    for chunk in answers.chunks(dxl::STREAM_BUFFER / 2) {
        back.push(chunk);
        while back.next().is_some() {}
    }
    assert_eq!((back.crc_errors, back.bad_lengths, back.skipped_bytes), (0, 0, 0), "the servos' answers are packets");
    // Silence longer than the longest packet fails any false start; then a ping, answered.
    d.push(&[0u8; dxl::MAX_PACKET + 8]);
    while d.next().is_some() {}
    // (A broadcast ping: the noise may have written a servo a new id, as a real bus takes.)
    let mut ping = Vec::new();
    dxl::encode_ping(&mut ping, dxl::BROADCAST_ID);
    d.push(&ping);
    let p = d.next().expect("a valid packet after the noise is found");
    let mut answer = Vec::new();
    chain.handle(&p, &mut answer);
    let mut back = Deframer::new();
    back.push(&answer);
    assert_eq!(std::iter::from_fn(|| back.next()).filter(|a| a.ping_answer().is_some()).count(), 3, "and every servo answers");
});
