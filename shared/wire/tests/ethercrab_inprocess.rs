//! ethercrab (an independent EtherCAT MainDevice) against the simulated Rokubi, in-process:
//! its frames go through `SubDevice::process` instead of a network interface (ethercrab's
//! PduTx/PduRx), so this needs no root. Discovery, EEPROM, the states to OP, CoE, and the
//! cyclic TxPDO with its working counter, as ethercrab does them.

use ethercrab::{std::ethercat_now, MainDevice, MainDeviceConfig, PduStorage, Timeouts};
use omav_wire::ethercat::{Reading, SubDevice, TXPDO_BYTES};
use std::cell::RefCell;

static PDU: PduStorage<16, { PduStorage::element_size(1100) }> = PduStorage::new();

#[test]
fn ethercrab_brings_the_simulated_rokubi_to_op_and_reads_its_txpdo() {
    let (mut tx, mut rx, pdu_loop) = PDU.try_split().expect("split once");
    let md = MainDevice::new(pdu_loop, Timeouts::default(), MainDeviceConfig { dc_static_sync_iterations: 0, ..MainDeviceConfig::default() });
    let sub = RefCell::new(SubDevice::new(4711));
    sub.borrow_mut().set_reading(&Reading { force_n: [1.0, -2.0, 3.5], torque_nm: [0.1, 0.2, -0.3], temperature_c: 30.0, ..Default::default() });
    let net = futures_lite::future::poll_fn(|cx| {
        tx.replace_waker(cx.waker());
        let mut replies = Vec::new();
        while let Some(frame) = tx.next_sendable_frame() {
            frame
                .send_blocking(|bytes| {
                    let mut b = bytes.to_vec();
                    sub.borrow_mut().process(&mut b).expect("an EtherCAT frame");
                    replies.push(b);
                    Ok(bytes.len())
                })
                .expect("send");
            for r in replies.drain(..) {
                rx.receive_frame(&r).expect("the reply is taken");
            }
        }
        std::task::Poll::<()>::Pending
    });
    let master = async {
        let group = md.init_single_group::<2, 256>(ethercat_now).await.expect("init");
        assert_eq!(group.len(), 1);
        {
            let sd = group.subdevice(&md, 0).unwrap();
            assert_eq!(sd.identity().vendor_id, 0xB07A);
            assert_eq!(sd.identity().product_id, 1);
            // ethercrab names a SubDevice by its SII order string.
            assert_eq!(sd.name(), "BFT-ROKS-ECAT-M8");
        }
        let group = group.into_op(&md).await.expect("to OP");
        let mut wkc = Vec::new();
        for _ in 0..5 {
            wkc.push(group.tx_rx(&md).await.expect("a cycle").working_counter);
        }
        let sd = group.subdevice(&md, 0).unwrap();
        let io = sd.io_raw();
        let inputs = io.inputs();
        assert_eq!(inputs.len(), TXPDO_BYTES, "ethercrab sized the inputs from the PDO mapping");
        let r = Reading::decode(inputs.try_into().unwrap());
        assert_eq!(r.force_n, [1.0, -2.0, 3.5]);
        assert_eq!(r.temperature_c, 30.0);
        // One read (inputs) and one write (the 1-byte output) per cycle: 1 + 2.
        assert!(wkc.iter().all(|w| *w == 3), "working counters {wkc:?}");
    };
    futures_lite::future::block_on(futures_lite::future::or(master, net));
    let s = sub.borrow();
    assert_eq!(s.state(), omav_wire::ethercat::al::OP);
    assert!(s.stats.eeprom_reads > 10 && s.stats.sdo_requests > 0 && s.stats.logical_cycles >= 5, "{:?}", s.stats);
    eprintln!("{:?}", s.stats);
}
