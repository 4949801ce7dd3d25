//! One publish → receive hop through the runtime helpers (iceoryx2 shared memory, same
//! process, busy polling), against a Unix-domain datagram socket pair carrying the same bytes.

use criterion::{criterion_group, criterion_main, Criterion};
use omav_messages::{topics, SensorsFt};
use omav_runtime::{Ports, DEFAULT_QOS};
use std::hint::black_box;
use std::os::unix::net::UnixDatagram;

fn bench(c: &mut Criterion) {
    let ns = format!("bench{}", std::process::id());
    let ports = Ports::new("omav-hop-bench", &ns).unwrap();
    let mut publ = ports.publisher(&topics::SENSORS_FT, &DEFAULT_QOS).unwrap();
    let mut sub = ports.subscriber(&topics::SENSORS_FT, &DEFAULT_QOS).unwrap();
    let msg = SensorsFt { force_b_n: [1.0, 2.0, 3.0], ..Default::default() };
    c.bench_function("hop_iceoryx2", |b| {
        b.iter(|| {
            publ.publish(black_box(msg)).unwrap();
            loop {
                if let Some(m) = sub.receive().unwrap() {
                    black_box(m);
                    break;
                }
            }
        })
    });
    let (a, bsock) = UnixDatagram::pair().unwrap();
    let size = core::mem::size_of::<SensorsFt>();
    let bytes = vec![7u8; size];
    let mut buf = vec![0u8; size];
    c.bench_function("hop_unix_datagram", |b| {
        b.iter(|| {
            a.send(black_box(&bytes)).unwrap();
            let n = bsock.recv(&mut buf).unwrap();
            black_box(&buf[..n]);
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
