//! `init` installs process-global state (the tracing subscriber, iceoryx2's logger), so it is
//! exercised once, in this test binary of its own, end to end: events from the main thread, a
//! span, another thread, iceoryx2's facade and the rate limiter all land in the JSON file with the
//! process's identity, and `read_logs` prints them back.

use omav_telemetry::{init, log_limited, read_logs, Format, LogOptions, RateLimit, TelemetryError};
use serde_json::Value;
use std::os::unix::fs::PermissionsExt;
use std::time::Duration;

#[test]
fn init_writes_identified_json_lines_and_routes_iceoryx2() {
    let dir = std::env::temp_dir().join(format!("omav-telemetry-init-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("control.log");
    // Set before any thread exists; this binary has no other test.
    std::env::set_var("RUST_LOG", "debug,iceoryx2=trace");

    let opts = LogOptions { service: "control".into(), namespace: "ns7".into(), pid: 4242, restart: 3, format: Format::Json, file: Some(file.clone()) };
    let guard = init(&opts).unwrap();
    assert!(guard.stderr_is_json());
    assert!(guard.iceoryx_routed());
    assert!(matches!(init(&opts), Err(TelemetryError::AlreadyInitialized(_))));

    tracing::info!(answer = 42, "hello");
    tracing::trace!("filtered out");
    tracing::info_span!("bringup", link = "eth0").in_scope(|| tracing::warn!(carrier = false, "link down"));
    let root = guard.span();
    std::thread::spawn(|| tracing::info!("from a thread that entered nothing")).join().unwrap();
    std::thread::spawn(move || root.in_scope(|| tracing::info!("from a thread inside the root"))).join().unwrap();
    iceoryx2_log::warn!(from "Node { name: n }", "iceoryx2 says {}", 1);
    iceoryx2_log::trace!("iceoryx2 trace");
    let mut limit = RateLimit::new(1, Duration::from_secs(1));
    let logged: Vec<bool> = (0..5u64).map(|i| log_limited!(limit, i * 100_000_000, tracing::Level::WARN, flap = i, "flapping")).collect();
    assert_eq!(logged, [true, false, false, false, false]);
    assert!(log_limited!(limit, 2_000_000_000, tracing::Level::WARN, flap = 5u64, "flapping"));
    drop(guard);

    assert_eq!(std::fs::metadata(&file).unwrap().permissions().mode() & 0o777, 0o600);
    let text = std::fs::read_to_string(&file).unwrap();
    let lines: Vec<Value> = text.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}"))).collect();
    for l in &lines {
        assert_eq!((l["service"].as_str(), l["namespace"].as_str(), l["pid"].as_u64(), l["restart"].as_u64()), (Some("control"), Some("ns7"), Some(4242), Some(3)), "{l}");
        assert!(omav_telemetry::parse_timestamp(l["timestamp"].as_str().unwrap()).is_some());
    }
    let msgs: Vec<&str> = lines.iter().map(|l| l["fields"]["message"].as_str().unwrap()).collect();
    assert_eq!(msgs, ["hello", "link down", "from a thread that entered nothing", "from a thread inside the root", "iceoryx2 says 1", "iceoryx2 trace", "flapping", "flapping"], "{text}");
    assert_eq!(lines[0]["fields"]["answer"], 42);
    assert_eq!(lines[0]["level"], "INFO");
    assert_eq!(lines[1]["spans"], serde_json::json!([{"name": "bringup", "link": "eth0"}]));
    assert!(lines[0].get("spans").is_none(), "the root span is not repeated: {}", lines[0]);
    assert_eq!((lines[4]["target"].as_str(), lines[4]["level"].as_str(), lines[4]["fields"]["origin"].as_str()), (Some("iceoryx2"), Some("WARN"), Some("\"Node { name: n }\"")));
    assert_eq!(lines[5]["level"], "TRACE");
    assert!(lines[5]["fields"].get("origin").is_none(), "an empty origin is left out: {}", lines[5]);
    assert!(lines[6]["fields"].get("suppressed").is_none());
    assert_eq!(lines[7]["fields"]["suppressed"], 4);

    let mut out = Vec::new();
    assert_eq!(read_logs(&dir, Some("control"), &mut out).unwrap(), 8);
    let out = String::from_utf8(out).unwrap();
    assert!(out.lines().nth(1).unwrap().ends_with(" WARN control[4242]#3 bringup{link=eth0}:init: link down carrier=false"), "{out}");
    assert!(out.lines().nth(7).unwrap().ends_with("flapping suppressed=4 flap=5"), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}
