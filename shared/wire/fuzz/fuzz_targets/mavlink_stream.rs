//! Any byte stream, cut into reads anywhere, into the serial line's deframer: never a panic,
//! never a full buffer, and a valid frame appended after the noise is still found (the
//! deframer resynchronises on whatever came before). The first byte of the input picks the
//! read sizes.
#![no_main]
use libfuzzer_sys::fuzz_target;
use omav_wire::mavlink::{self, stream::StreamDeframer};

fuzz_target!(|data: &[u8]| {
    let Some((&cut, bytes)) = data.split_first() else { return };
    let cut = 1 + cut as usize;
    let (mut d, mut stats) = (StreamDeframer::new(), mavlink::LinkStats::default());
    for chunk in bytes.chunks(cut) {
        assert_eq!(d.push(chunk), chunk.len(), "there is always room for a read");
        while d.next(&mut stats, None).is_some() {}
        assert!(d.pending() <= mavlink::MAX_FRAME);
    }
    // Silence longer than the longest frame completes (and fails) any false start the noise
    // left open; then the frame that must be found.
    d.push(&[0u8; mavlink::MAX_FRAME + 8]);
    while d.next(&mut stats, None).is_some() {}
    let mut s = mavlink::Sender::new(1, 1);
    let mut frame = [0u8; mavlink::MAX_FRAME];
    let n = s.frame(&mavlink::heartbeat(0, true), &mut frame, None);
    d.push(&frame[..n]);
    let found = d.next(&mut stats, None);
    assert!(matches!(found, Some((_, mavlink::MavMessage::HEARTBEAT(_)))), "a valid frame after the noise is found");
});
