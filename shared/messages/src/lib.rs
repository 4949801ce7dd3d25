//! Every message that crosses a process boundary in the OMAV flight stack, with its topic name.
//!
//! Messages are `#[repr(C)]`, `Copy`, fixed-size and iceoryx2 `ZeroCopySend`, so they travel
//! through shared memory as they are. Values are f64 SI units; units and frames are in the field
//! names (`force_b_n`: newtons in the body frame; `q_wb`: Hamilton quaternion, w first, rotating
//! body vectors into the world). Each type is declared once with [`ros_struct!`], which also
//! derives its ROS 2 `.msg` schema and CDR encoding (for MCAP logs that Foxglove, PlotJuggler
//! and rosbag2 open as they are) and its finite-value check. [`Validate`] adds range checks:
//! every boundary calls it and rejects (and counts) what fails, never passing it on.
//!
//! Topic names live beside their types in [`topics`]; the manifest is checked against them.

pub mod cdr;
pub mod field;
pub mod topics;
mod types;

pub use field::Field;
pub use iceoryx2::prelude::ZeroCopySend;
pub use types::*;

use cdr::{CdrError, CdrReader, CdrWriter};

/// The ROS 2 package our own message definitions live in.
pub const ROS_PACKAGE: &str = "omav_msgs";

/// A struct with a ROS 2 schema and a CDR encoding.
pub trait RosType: Field {
    /// The short name (`SensorsFt`); the full name is `omav_msgs/msg/SensorsFt`.
    const SHORT_NAME: &'static str;
    /// The `.msg` body of this type alone.
    fn ros_definition() -> String;

    /// `omav_msgs/msg/SensorsFt`: the MCAP schema name.
    fn ros_full_name() -> String {
        format!("{ROS_PACKAGE}/msg/{}", Self::SHORT_NAME)
    }

    /// The complete `ros2msg` schema text: this definition, then every nested one after a
    /// separator line, as rosbag2 writes it.
    fn ros2msg_schema() -> String {
        let mut deps = Vec::new();
        Self::ros_deps_of_fields(&mut deps);
        let mut s = Self::ros_definition();
        let mut seen: Vec<&str> = Vec::new();
        for (name, def) in &deps {
            if seen.contains(name) {
                continue;
            }
            seen.push(name);
            s.push_str(&"=".repeat(80));
            s.push_str(&format!("\nMSG: {ROS_PACKAGE}/{name}\n"));
            s.push_str(def);
        }
        s
    }

    /// The nested definitions that this type's fields need.
    fn ros_deps_of_fields(out: &mut Vec<(&'static str, String)>);

    /// Encodes into `buf` (cleared first) as CDR with its encapsulation header.
    fn encode_cdr(&self, buf: &mut Vec<u8>) {
        let mut w = CdrWriter::new(buf);
        self.write(&mut w);
    }

    /// Decodes a whole CDR buffer.
    fn decode_cdr(buf: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(buf)?;
        let v = Self::read(&mut r)?;
        r.finish()?;
        Ok(v)
    }
}

/// A message published on a topic: it carries the common [`Header`].
pub trait Message: RosType + Validate + ZeroCopySend + Default + core::fmt::Debug + 'static {
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
}

/// Why a message failed validation at a boundary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Invalid {
    /// The named field holds a NaN or an infinity.
    NonFinite(&'static str),
    /// The named field is outside its physical or declared range.
    OutOfRange(&'static str),
    /// The quaternion in the named field is not of unit norm (|‖q‖ − 1| > [`QUAT_NORM_TOL`]).
    NotUnit(&'static str),
}

impl core::fmt::Display for Invalid {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Invalid::NonFinite(n) => write!(f, "field `{n}` is not finite"),
            Invalid::OutOfRange(n) => write!(f, "field `{n}` is out of range"),
            Invalid::NotUnit(n) => write!(f, "quaternion `{n}` is not of unit norm"),
        }
    }
}

impl std::error::Error for Invalid {}

/// How far a quaternion's norm may stray from 1 before it is rejected. Integrators and f64
/// round-off stay far inside this; a corrupted or unnormalised quaternion does not.
pub const QUAT_NORM_TOL: f64 = 1e-6;

/// Finite values and ranges: what every boundary checks before using a message.
pub trait Validate {
    fn validate(&self) -> Result<(), Invalid>;
}

/// Range checks beyond finiteness, written per type in `types.rs`.
pub trait RangeCheck {
    fn check_ranges(&self) -> Result<(), Invalid> {
        Ok(())
    }
}

/// Declares a `#[repr(C)]`, `Copy`, `ZeroCopySend` struct and derives its ROS 2 schema, CDR
/// encoding and finite check from the field list, so the three can never disagree.
#[macro_export]
macro_rules! ros_struct {
    (
        $(#[$meta:meta])*
        pub struct $name:ident {
            $( $(#[$fmeta:meta])* pub $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Default, $crate::ZeroCopySend)]
        #[repr(C)]
        pub struct $name {
            $( $(#[$fmeta])* pub $field: $ty ),*
        }

        impl $crate::Field for $name {
            fn ros_type() -> String {
                format!("{}/{}", $crate::ROS_PACKAGE, stringify!($name))
            }
            fn ros_deps(out: &mut Vec<(&'static str, String)>) {
                // Depth first: a nested type's own dependencies follow it.
                out.push((stringify!($name), <$name as $crate::RosType>::ros_definition()));
                <$name as $crate::RosType>::ros_deps_of_fields(out);
            }
            fn write(&self, w: &mut $crate::cdr::CdrWriter<'_>) {
                $( $crate::Field::write(&self.$field, w); )*
            }
            fn read(r: &mut $crate::cdr::CdrReader<'_>) -> Result<Self, $crate::cdr::CdrError> {
                Ok(Self { $( $field: <$ty as $crate::Field>::read(r)? ),* })
            }
            fn is_finite(&self) -> bool {
                true $( && $crate::Field::is_finite(&self.$field) )*
            }
        }

        impl $crate::RosType for $name {
            const SHORT_NAME: &'static str = stringify!($name);
            fn ros_definition() -> String {
                let mut s = String::new();
                $( s.push_str(&format!("{} {}\n", <$ty as $crate::Field>::ros_type(), stringify!($field))); )*
                s
            }
            fn ros_deps_of_fields(out: &mut Vec<(&'static str, String)>) {
                $( <$ty as $crate::Field>::ros_deps(out); )*
            }
        }

        impl $name {
            /// The name of the first field holding a non-finite value, if any.
            pub fn first_non_finite(&self) -> Option<&'static str> {
                $( if !$crate::Field::is_finite(&self.$field) { return Some(stringify!($field)); } )*
                None
            }
        }

        impl $crate::Validate for $name {
            fn validate(&self) -> Result<(), $crate::Invalid> {
                if let Some(f) = self.first_non_finite() {
                    return Err($crate::Invalid::NonFinite(f));
                }
                $crate::RangeCheck::check_ranges(self)
            }
        }
    };
}

/// Implements [`Message`] for types whose first field is `header: Header`.
macro_rules! impl_message {
    ($($t:ty),* $(,)?) => {
        $(impl Message for $t {
            fn header(&self) -> &Header { &self.header }
            fn header_mut(&mut self) -> &mut Header { &mut self.header }
        })*
    };
}
pub(crate) use impl_message;

/// Checks that a w-first quaternion is finite and of unit norm.
pub fn check_unit_quat(q: &[f64; 4], name: &'static str) -> Result<(), Invalid> {
    let n2: f64 = q.iter().map(|v| v * v).sum();
    if (n2.sqrt() - 1.0).abs() > QUAT_NORM_TOL {
        return Err(Invalid::NotUnit(name));
    }
    Ok(())
}

/// Checks `lo <= v <= hi` for every element.
pub fn check_range(v: &[f64], lo: f64, hi: f64, name: &'static str) -> Result<(), Invalid> {
    if v.iter().all(|x| *x >= lo && *x <= hi) {
        Ok(())
    } else {
        Err(Invalid::OutOfRange(name))
    }
}

#[cfg(test)]
mod tests;
