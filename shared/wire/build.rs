//! Generates the Rust code of the OMAV MAVLink dialect (mavlink/omav.xml) with mavlink-bindgen
//! into OUT_DIR; `src/mavlink.rs` includes it.

fn main() {
    let out = std::env::var("OUT_DIR").expect("cargo sets OUT_DIR");
    let xml = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("mavlink/omav.xml");
    let bindings = mavlink_bindgen::generate(mavlink_bindgen::XmlDefinitions::Files(vec![xml]), &out).unwrap_or_else(|e| panic!("mavlink/omav.xml: {e}"));
    mavlink_bindgen::emit_cargo_build_messages(&bindings);
}
