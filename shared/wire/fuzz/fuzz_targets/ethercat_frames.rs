//! A sequence of arbitrary frames (each prefixed by a length byte pair) into one simulated
//! Rokubi: its parser, registers, AL state machine, EEPROM interface, mailbox and FMMUs see
//! them in turn (state carries over). An error or an answer, never a panic; a frame it
//! answers keeps its length; and the TxPDO decoder takes any 77 bytes.
#![no_main]
use libfuzzer_sys::fuzz_target;
use omav_wire::ethercat::{Reading, SubDevice, TXPDO_BYTES};

fuzz_target!(|data: &[u8]| {
    let mut s = SubDevice::new(1);
    let mut rest = data;
    while rest.len() >= 2 {
        let n = (u16::from_le_bytes([rest[0], rest[1]]) as usize).min(rest.len() - 2);
        let mut frame = rest[2..2 + n].to_vec();
        let len = frame.len();
        let _ = s.process(&mut frame);
        assert_eq!(frame.len(), len);
        rest = &rest[2 + n..];
    }
    if data.len() >= TXPDO_BYTES {
        let _ = Reading::decode(data[..TXPDO_BYTES].try_into().unwrap());
    }
});
